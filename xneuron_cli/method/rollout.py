"""Step 1, ``rollout``: run the policy for S episodes of T steps and record activations H and attributes A.

At step t the policy sees observation o_t, its neurons take activations h_t, it acts u_t, and the env's
attributes a_t are measured after that action. An episode that ends before T leaves NaN behind its length.
Where the env's exact state is a flat vector (MuJoCo), the state before each action is recorded too, so
that later steps branch from any moment without replaying the episode up to it.
"""

from __future__ import annotations

from contextlib import closing

import numpy as np

from xneuron_cli.config import RolloutConfig
from xneuron_cli.envs import Env
from xneuron_cli.errors import Interrupted, XNeuronError
from xneuron_cli.policies import Policy
from xneuron_cli.sim.pair import open_pair
from xneuron_cli.sim.units import Runtime, check_scheduler, keep_opened, open_cached, run_units
from xneuron_cli.store import Store
from xneuron_cli.store.records import ROLLOUT, RolloutInfo
from xneuron_cli.store.steps import Step, run_step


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


def rollout(store: Store, config: RolloutConfig, policy: str | Policy, runtime: Runtime | None = None,
            activation: str | None = None, normalizer: str | None = None) -> RolloutInfo:  # fmt: skip
    """Record ``config.episodes`` episodes of ``policy`` into ``store/rollout``. Returns its record, whose ``ran`` says
    ``"cached"``, ``"resumed"`` or ``"new"``.

    Episodes are the work units: ``runtime.workers`` local processes or a Dask ``runtime.scheduler`` run them, each
    writing its own chunks; the arrays are the same bit for bit wherever they ran. ``activation`` names the hidden
    activation of an SB3 zip that does not say it in plain text; ``normalizer`` a ``vecnormalize.pkl`` that is not
    beside the model (one beside it is used without being named).
    """
    rt = runtime or Runtime()
    check_scheduler(rt.scheduler, rt.tls)
    sim, pol = open_pair(config.env, config.env_kwargs, policy, activation, normalizer)
    if isinstance(policy, Policy):  # an in-memory policy: its units run here, on a pair this process keeps
        if rt.workers > 1 or rt.scheduler:
            sim.close()
            raise XNeuronError("an in-memory policy runs in this process only; use workers=1 and no scheduler, or save it to a file")
        keep_opened(config.env, config.env_kwargs, pol, open_pair(config.env, config.env_kwargs, pol))
    stored = config.stored(pol.fingerprint)

    def compute(group, status: str) -> dict:
        info = RolloutInfo(stored, pol.source, sim.attribute_names, sim.attribute_units, pol.neuron_names, pol.layer_sizes,
                           pol.describe(), sim.describe(), activation)  # fmt: skip
        group.attrs.update(info.attrs())
        done = _arrays(store, group, sim, pol, config.episodes, config.steps)["done"]
        finished = done[:]
        if rt.on_start:
            rt.on_start(total=config.episodes, already=int(finished.sum()))
        todo = [s for s in range(config.episodes) if not finished[s]]
        try:
            with closing(run_units(rollout_unit, str(store.path), todo, rt.workers, rt.scheduler, rt.tls)) as finished_units:
                for s in finished_units:  # closing: a Ctrl-C in this loop still stops the workers at once
                    done[s] = True
                    Store.sync(done, (s,))
                    if rt.progress:
                        rt.progress(1)
        except KeyboardInterrupt as exc:  # what is kept is what the store marks done (the signal may land between the two)
            raise Interrupted(ROLLOUT, int(np.count_nonzero(done[:])), config.episodes, "episodes") from exc
        return {"mean_abs_activation": _mean_abs(group["activations"])}

    try:
        ran = run_step(store, Step(ROLLOUT, stored, compute, units=("done", 1)), rt.force)
    finally:
        sim.close()
    return RolloutInfo.read(store).as_ran(ran)


def rollout_unit(store_path: str, s: int) -> int:
    """Record episode ``s`` into its own chunks (runs in any process that sees the store)."""
    store = Store(store_path, create=False)
    group = store.root[ROLLOUT]
    info = RolloutInfo.of(group)
    sim, pol = open_cached(info.env, info.env_kwargs, info.policy, info.policy_fingerprint, info.policy_activation,
                           info.policy_normalizer)  # fmt: skip
    record = run_episode(sim, pol, episode_seed(info.seed, s), info.steps)
    record["episode_seeds"] = np.int64(episode_seed(info.seed, s))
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
