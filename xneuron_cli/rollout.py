"""Step 1, ``rollout``: run the policy for S episodes of T steps and record activations H and attributes A.

At step t the policy sees observation o_t, its neurons take activations h_t, it acts u_t, and the env's
attributes a_t are measured after that action. An episode that ends before T leaves NaN behind its length.
Where the env's exact state is a flat vector (MuJoCo), the state before each action is recorded too, so
that later steps branch from any moment without replaying the episode up to it.
"""

from __future__ import annotations

import numpy as np

from xneuron_cli.config import RolloutConfig, validated
from xneuron_cli.envs import Env
from xneuron_cli.policies import Policy
from xneuron_cli.errors import XNeuronError
from xneuron_cli.parallel import check_scheduler, keep_opened, open_cached, run_units
from xneuron_cli.session import Progress, open_pair
from xneuron_cli.store import Store


def episode_seed(seed: int, episode: int) -> int:
    """The env seed of episode ``episode``: independent of how many episodes are run."""
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])


def run_episode(env: Env, policy: Policy, seed: int, steps: int) -> dict[str, np.ndarray]:
    """One recorded episode, NaN-padded to ``steps`` if the env ends it early."""
    m, n = len(env.attribute_names), policy.n_neurons
    out = {
        "observations": np.full((steps, env.observation_size), np.nan, np.float32),
        "actions": np.full((steps, policy.act_size), np.nan, np.float32),
        "activations": np.full((steps, n), np.nan, np.float32),
        "attributes": np.full((steps, m), np.nan, np.float64),
        "rewards": np.full(steps, np.nan, np.float64),
    }
    if env.state_size:
        out["states"] = np.full((steps, env.state_size), np.nan, np.float64)
    obs = env.reset(seed)
    length = steps
    for t in range(steps):
        if env.state_size:
            out["states"][t] = env.snapshot()
        action, activations = policy.act(obs)
        out["observations"][t], out["actions"][t], out["activations"][t] = obs, action, activations
        obs, reward, done, _ = env.step(action)
        out["attributes"][t], out["rewards"][t] = env.attributes(), reward
        if done:
            length = t + 1
            break
    out["length"] = np.int64(length)
    return out


def rollout(
    store: Store,
    env: str,
    policy: str | Policy,
    episodes: int,
    steps: int,
    seed: int = 0,
    env_kwargs: dict | None = None,
    force: bool = False,
    progress: Progress | None = None,
    workers: int = 1,
    scheduler: str | None = None,
    on_start=None,
    activation: str | None = None,
    tls: dict[str, str] | None = None,
) -> str:
    """Record ``episodes`` episodes into ``store/rollout``. Returns ``"cached"``, ``"resumed"`` or ``"new"``.

    Episodes are the work units: ``workers`` local processes or a Dask ``scheduler`` run them, each
    writing its own chunks; the arrays are the same bit for bit wherever they ran.
    """
    check_scheduler(scheduler, tls)
    sim, pol = open_pair(env, env_kwargs or {}, policy, activation)
    if isinstance(policy, Policy):  # an in-memory policy: its units run here, on a pair this process keeps
        if workers > 1 or scheduler:
            sim.close()
            raise XNeuronError("an in-memory policy runs in this process only; use workers=1 and no scheduler, or save it to a file")
        keep_opened(env, env_kwargs or {}, pol, open_pair(env, env_kwargs or {}, pol))
    config = validated(
        RolloutConfig, env=env, env_kwargs=env_kwargs or {}, policy_fingerprint=pol.fingerprint,
        episodes=episodes, steps=steps, seed=seed,
    )  # fmt: skip
    with store.writing("rollout"):
        group, status = store.begin("rollout", config.model_dump(), force, units=("done", 1))
        if status == "cached":
            sim.close()
            return status
        group.attrs.update(
            {
                "policy": pol.source, "policy_info": pol.describe(), "env": env, "env_info": sim.describe(),
                "attribute_names": sim.attribute_names, "attribute_units": sim.attribute_units,
                "neuron_names": pol.neuron_names, "layer_sizes": pol.layer_sizes, "policy_activation": activation,
            }
        )  # fmt: skip
        arrays = _arrays(store, group, sim, pol, episodes, steps)
        sim.close()
        done = arrays["done"]
        finished = done[:]
        if on_start:
            on_start(total=episodes, already=int(finished.sum()))
        todo = [s for s in range(episodes) if not finished[s]]
        for s in run_units(rollout_unit, str(store.path), todo, workers, scheduler, tls):
            done[s] = True
            Store.sync(done, (s,))
            if progress:
                progress(1)
        store.complete("rollout", mean_abs_activation=_mean_abs(group["activations"]))
    return "resumed" if status == "resume" else "new"


def rollout_unit(store_path: str, s: int) -> int:
    """Record episode ``s`` into its own chunks (runs in any process that sees the store)."""
    store = Store(store_path, create=False)
    group = store.root["rollout"]
    config = group.attrs["config"]
    sim, pol = open_cached(config["env"], config["env_kwargs"], group.attrs["policy"], config["policy_fingerprint"],
                           group.attrs.get("policy_activation"))  # fmt: skip
    record = run_episode(sim, pol, episode_seed(config["seed"], s), config["steps"])
    record["episode_seeds"] = np.int64(episode_seed(config["seed"], s))
    for name, value in record.items():
        group[name][s] = value
        Store.sync(group[name], (s,))
    return s


def _mean_abs(activations) -> float:
    """mean |h| over all episodes, steps and neurons, one episode in memory at a time."""
    total, count = 0.0, 0
    for s in range(activations.shape[0]):
        h = np.abs(activations[s])
        total += float(np.nansum(h, dtype=np.float64))
        count += int(np.count_nonzero(~np.isnan(h)))
    return total / count


def _arrays(store: Store, group, env: Env, policy: Policy, s: int, t: int) -> dict:
    """The rollout arrays, chunked one episode per chunk so episodes are written (and resumed) independently."""
    m, n, d, a = len(env.attribute_names), policy.n_neurons, env.observation_size, policy.act_size
    spec = {
        "observations": ((s, t, d), "float32", np.nan),
        "actions": ((s, t, a), "float32", np.nan),
        "activations": ((s, t, n), "float32", np.nan),
        "attributes": ((s, t, m), "float64", np.nan),
        "rewards": ((s, t), "float64", np.nan),
        "length": ((s,), "int64", 0),
        "episode_seeds": ((s,), "int64", 0),
        "done": ((s,), "bool", False),
    }
    if env.state_size:
        spec["states"] = ((s, t, env.state_size), "float64", np.nan)
    return {
        name: store.array(group, name, shape, (1, *shape[1:]), dtype, fill)
        for name, (shape, dtype, fill) in spec.items()
    }
