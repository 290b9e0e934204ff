"""How fast `intervene` branches, against the simulator's own limit and the paper's re-run protocol.

    python benchmarks/bench_intervene.py --json            # gym:Ant-v4, pd_sac_ant.npz, S=4 T=200 R=4 w=1
    python benchmarks/bench_intervene.py --memory --json   # also S=20, T=1000: peak RSS of rollout + intervene
    python benchmarks/bench_intervene.py --env metadrive-like --json   # the bundled driving policy, empty road
    python benchmarks/bench_intervene.py --env metadrive-like --density 2 --json   # ... in traffic
    python benchmarks/bench_intervene.py --screen 32 --json   # --screen K against the full run, on the 2048-neuron walker

Figures:
- branch_limit_steps_per_s (MuJoCo): the branches' own physics: `mujoco.rollout` from the state at every
  intervene moment, N copies (one per neuron), with the recorded actions of steps t0..t0+w, on all cores;
  ratio_to_branch_limit is intervene's rate against it (the figure to meet). Measured after each intervene.
- limit_steps_per_s: for MuJoCo, physics only: `mujoco.rollout` of the same model from the recorded states
  with zero controls for 20 steps (a collapsing Ant: another workload, kept as a second column), the env's frame skip per env step, one thread per core; measured just before and just
  after `intervene` and averaged (the machine's load drifts). For metadrive-like (pure Python, one core per
  process): one env's own step rate (`env.step` with recorded actions, no policy) times the worker processes.
- xneuron_steps_per_s: branch env-steps (S R N (w+1)) per second of wall time in `intervene`.
- naive_s_per_intervention: the paper's protocol, rerunning the episode from reset to t0 + w with one env and
  a batch-1 policy for each intervention, timed on a subset of neurons.
- ratio_to_limit, speedup_vs_naive, xneuron_s_per_intervention, peak RSS of this process and its children,
  and the load average when the run started and ended.
The intervene and limit figures are those of the median of ``--rounds`` rounds (by ratio), each round a
limit, an intervene (forced after the first) and a limit; every round's ratio and time are printed too.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import threading
import time
from pathlib import Path

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from xneuron_cli.config import InterveneConfig, RolloutConfig
from xneuron_cli.method.intervene import intervene
from xneuron_cli.method.rollout import rollout
from xneuron_cli.sim.pair import open_from_store
from xneuron_cli.sim.units import Runtime
from xneuron_cli.store import Store

ROOT = Path(__file__).resolve().parents[1]
ANT = ROOT.parent / "shared" / "external-policies" / "pd_sac_ant.npz"
#: env -> (policy, env kwargs)
SETUPS = {"gym:Ant-v4": (str(ANT), {"use_contact_forces": True}), "metadrive-like": ("metadrive-like", {})}


def _full_state(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """The ``mjSTATE_FULLPHYSICS`` vector ``mujoco.rollout`` starts a rollout from."""
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    buf = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, buf, spec)
    return buf


def _rollout_rate(model: mujoco.MjModel, initial: np.ndarray, control: np.ndarray, env_steps: int, warm: int) -> float:
    """Env-steps per second of ``mujoco.rollout`` from each initial state (``env_steps`` env steps each), one
    thread per core, after a warm-up on the first ``warm`` rollouts."""
    datas = [mujoco.MjData(model) for _ in range(os.cpu_count() or 1)]
    mj_rollout.rollout(model, datas, initial[:warm], control[:warm])
    start = time.perf_counter()
    mj_rollout.rollout(model, datas, initial, control)
    return len(initial) * env_steps / (time.perf_counter() - start)


def physics_limit(store: Store, steps_per_rollout: int = 20) -> float:
    """Env-steps per second of bare physics on all cores, from the states the branches start from."""
    env, _ = open_from_store(store)
    model, frame_skip = env.model, env.env.frame_skip
    roll = store.group("rollout")
    states = []
    for s in range(roll["length"].shape[0]):
        env.reset(int(roll["episode_seeds"][s]))
        for t in range(0, int(roll["length"][s]), 10):
            states.append(_full_state(model, env.data))
            for k in range(min(10, int(roll["length"][s]) - t)):
                env.step(roll["actions"][s, t + k])
    initial = np.stack(states)
    control = np.zeros((len(initial), steps_per_rollout * frame_skip, model.nu))
    return _rollout_rate(model, initial, control, steps_per_rollout, warm=len(initial))


def branch_limit(store: Store) -> float:
    """Env-steps per second of the branches' own physics on all cores: ``mujoco.rollout`` from the exact
    state at every intervene moment t0, one copy per neuron (the N branches of a moment), with the recorded
    actions of steps t0 .. t0 + w (what an unperturbed branch takes; a perturbed one differs only in its
    first action), each held for the env's frame skip. intervene's limit on this machine: its own
    workload with the policy, the observation and the attributes taken away."""
    env, _ = open_from_store(store)
    model, frame_skip = env.model, env.env.frame_skip
    roll, inter = store.group("rollout"), store.group("intervene")
    window, t0 = int(inter.attrs["config"]["window"]), inter["t0"][:]
    actions, n = roll["actions"][:], roll["activations"].shape[2]
    states, controls = [], []
    for s in range(t0.shape[0]):
        env.reset(int(roll["episode_seeds"][s]))
        t = 0
        for moment in sorted(int(m) for m in t0[s] if m >= 0):
            for k in range(t, moment):
                env.step(actions[s, k])
            t = moment
            states.append(_full_state(model, env.data))
            controls.append(np.repeat(actions[s, moment : moment + window + 1], frame_skip, axis=0))
    initial = np.repeat(np.stack(states), n, axis=0)
    control = np.repeat(np.stack(controls), n, axis=0)
    return _rollout_rate(model, initial, control, window + 1, warm=64)


def single_env_rate(store: Store) -> float:
    """Env-steps per second of one env in this process, replaying the recorded actions (no policy)."""
    env, _ = open_from_store(store)
    roll = store.group("rollout")
    seeds, lengths, actions = roll["episode_seeds"][:], roll["length"][:], roll["actions"][:]  # no zarr reads in the loop
    count, start = 0, time.perf_counter()
    for s in range(len(seeds)):
        env.reset(int(seeds[s]))
        for t in range(int(lengths[s])):
            env.step(actions[s, t])
            env.attributes()
            count += 1
    return count / (time.perf_counter() - start)


def limit(store: Store, workers: int) -> float:
    if store.group("rollout").attrs["config"]["env"].startswith("gym:"):
        return physics_limit(store)
    return single_env_rate(store) * workers


def naive_seconds(store: Store, neurons: int) -> float:
    """Seconds per intervention when every intervention reruns its episode from reset (the paper's protocol)."""
    env, policy = open_from_store(store)
    roll, inter = store.group("rollout"), store.group("intervene")
    window, magnitude = inter.attrs["config"]["window"], inter.attrs["magnitude"]
    t0 = inter["t0"][:]
    chosen = np.linspace(0, policy.n_neurons - 1, neurons).astype(int)
    count, start = 0, time.perf_counter()
    for s in range(t0.shape[0]):
        for r in range(t0.shape[1]):
            for n in chosen:
                offset = np.zeros(policy.n_neurons)
                offset[n] = magnitude
                obs = env.reset(int(roll["episode_seeds"][s]))
                for t in range(int(t0[s, r]) + window + 1):
                    action, _ = policy.act(obs, offset if t == t0[s, r] else None)
                    obs, _, _, _ = env.step(action)
                    env.attributes()
                count += 1
    return (time.perf_counter() - start) / count


def peak_rss_mb() -> dict[str, float]:
    return {
        "self": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "children": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
    }


def load() -> str:
    return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def profile_intervene(store: Store, window: int, repeats: int, workers: int) -> dict | None:
    """Rerun intervene (forced) with wall-clock timers on its parts (workers=1 only).

    The lockstep lanes run in threads, so their parts (forwards, ``step_many``) are summed over lanes and
    overlap each other: they add up to more than the lockstep wall time they share.
    """
    if workers != 1:
        return None
    import xneuron_cli.method.intervene as iv
    from xneuron_cli.policies.base import Policy
    from xneuron_cli.sim.snapshots import MomentSnapshots

    env, _ = open_from_store(store)
    timed = {
        "lockstep branches (wall)": (iv, "branches"),
        "moment state reads / replay (MomentSnapshots.at)": (MomentSnapshots, "at"),
        "store writes + fsync (Store.sync)": (Store, "sync"),
        "lanes: policy forwards, by row (summed over lanes)": (Policy, "act"),
        "lanes: step_many, physics + obs + attributes (summed over lanes)": (type(env), "step_many"),
    }
    totals = dict.fromkeys(timed, 0.0)
    lock = threading.Lock()

    def timer(label, fn):
        def wrapped(*args, **kwargs):
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                with lock:
                    totals[label] += time.perf_counter() - start

        return wrapped

    originals = {label: getattr(owner, name) for label, (owner, name) in timed.items()}
    for label, (owner, name) in timed.items():
        setattr(owner, name, staticmethod(timer(label, originals[label])) if owner is Store else timer(label, originals[label]))
    try:
        start = time.perf_counter()
        intervene(store, InterveneConfig(window=window, repeats=repeats), Runtime(workers=1, force=True))
        total = time.perf_counter() - start
    finally:
        for label, (owner, name) in timed.items():
            setattr(owner, name, staticmethod(originals[label]) if owner is Store else originals[label])
    outside = total - sum(v for k, v in totals.items() if not k.startswith("lanes"))
    return {"total": total, **totals, "other (unit setup, zarr, the upfront env/policy check)": outside}


def bench(
    env: str, episodes: int, steps: int, repeats: int, window: int, workers: int, naive_neurons: int,
    profile: bool = False, rounds: int = 3, density: int = 0,
) -> dict:  # fmt: skip
    """Rollout once, then ``rounds`` rounds of (limit, intervene, limit); the figures are the median round's.

    The limit is measured right before and after each intervene because the machine's speed drifts (on a
    shared VM by +-20% within a minute); each round's ratio uses its own limit.
    """
    policy, kwargs = SETUPS[env]
    if density:
        kwargs = {**kwargs, "density": density}
    load_start = load()
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(Path(tmp) / "bench")
        t = time.perf_counter()
        rollout(store, RolloutConfig(env=env, env_kwargs=kwargs, episodes=episodes, steps=steps, seed=0), policy, Runtime(workers=workers))
        rollout_s = time.perf_counter() - t
        n = store.group("rollout")["activations"].shape[2]
        per_round = []
        for k in range(rounds):
            before = limit(store, workers)
            t = time.perf_counter()
            intervene(store, InterveneConfig(window=window, repeats=repeats), Runtime(workers=workers, force=k > 0))
            wall = time.perf_counter() - t
            after = limit(store, workers)
            interventions = int(store.group("intervene").attrs["episodes_used"]) * repeats * n
            rate, steps_per_s = (before + after) / 2, interventions * (window + 1) / wall
            figures = {"intervene_s": wall, "limit_before_after": [before, after], "limit_steps_per_s": rate,
                       "xneuron_steps_per_s": steps_per_s, "ratio_to_limit": steps_per_s / rate}  # fmt: skip
            if env.startswith("gym:"):
                own = branch_limit(store)
                figures |= {"branch_limit_steps_per_s": own, "ratio_to_branch_limit": steps_per_s / own}
            per_round.append(figures)
        key = "ratio_to_branch_limit" if env.startswith("gym:") else "ratio_to_limit"
        median = sorted(per_round, key=lambda r: r[key])[len(per_round) // 2]
        naive = naive_seconds(store, naive_neurons)
        per = median["intervene_s"] / interventions
        gap = profile_intervene(store, window, repeats, workers) if profile else None
        return {
            "env": env, "env_kwargs": kwargs, "policy": Path(policy).name, "neurons": n, "S": episodes, "T": steps, "R": repeats, "w": window,
            "workers": workers, "rounds": rounds, "rollout_s": rollout_s, **median,
            "naive_s_per_intervention": naive, "xneuron_s_per_intervention": per, "speedup_vs_naive": naive / per,
            "ratio_to_limit_by_round": [r["ratio_to_limit"] for r in per_round],
            "ratio_to_branch_limit_by_round": [r.get("ratio_to_branch_limit") for r in per_round],
            "intervene_s_by_round": [r["intervene_s"] for r in per_round],
            "peak_rss_mb": peak_rss_mb(), "load_start": load_start, "load_end": load(),
        } | ({"profile_s": gap} if gap else {})  # fmt: skip


def memory(workers: int) -> dict:
    """Peak RSS of rollout + intervene at S=20, T=1000 on Ant (streamed to the store one unit at a time).

    Run it in a fresh process (``--memory-only``): ``ru_maxrss`` is a high-water mark, so anything measured
    before in the same process would count.
    """
    policy, kwargs = SETUPS["gym:Ant-v4"]
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(Path(tmp) / "mem")
        t = time.perf_counter()
        rollout(store, RolloutConfig(env="gym:Ant-v4", env_kwargs=kwargs, episodes=20, steps=1000, seed=0), policy, Runtime(workers=workers))
        intervene(store, InterveneConfig(window=1, repeats=1), Runtime(workers=workers))
        return {"S": 20, "T": 1000, "R": 1, "w": 1, "workers": workers, "seconds": time.perf_counter() - t,
                "peak_rss_mb": peak_rss_mb(), "load_end": load()}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--env", choices=sorted(SETUPS), default="gym:Ant-v4")
    parser.add_argument("--memory", action="store_true", help="also measure S=20, T=1000 on Ant")
    parser.add_argument("--memory-only", action="store_true", help="only the S=20, T=1000 measurement")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--window", type=int, default=1)
    parser.add_argument("--workers", type=int, default=1, help="intervene's own lockstep threads use all cores already")
    parser.add_argument("--naive-neurons", type=int, default=4)
    parser.add_argument("--profile", action="store_true", help="also say where intervene's time goes (workers=1)")
    parser.add_argument("--density", type=int, default=0, help="metadrive-like's traffic density (0: the empty road)")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of (limit, intervene, limit); the median round is reported")
    parser.add_argument("--screen", type=int, default=0, help="instead: intervene --screen K against the full run on the wide "
                        "walker (checkpoints/halfcheetah-wide.zip), as benchmarks/bench_screen.py measures it")  # fmt: skip
    args = parser.parse_args()
    if args.screen:
        from bench_screen import bench as screen_bench  # beside this file

        result = screen_bench(str(ROOT / "checkpoints" / "halfcheetah-wide.zip"), "gym:HalfCheetah-v5", {}, args.episodes, args.steps,
                              args.repeats, args.window, args.screen, 4, 32, [8, 16, 32, 64, 128, 256], ["speed_up", "stop", "jump"])  # fmt: skip
    elif args.memory_only:
        result = {"memory": memory(args.workers)}
    else:
        result = bench(args.env, args.episodes, args.steps, args.repeats, args.window, args.workers, args.naive_neurons, args.profile, args.rounds, args.density)
        if args.memory:
            result["memory"] = memory(args.workers)
    print(json.dumps(result, indent=2) if args.json else "\n".join(f"{k}: {v}" for k, v in result.items()))


if __name__ == "__main__":
    main()
