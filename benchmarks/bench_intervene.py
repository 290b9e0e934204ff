"""How fast `intervene` branches, against MuJoCo's own limit and the paper's re-run protocol.

    python benchmarks/bench_intervene.py --json            # gym:Ant-v4, pd_sac_ant.npz, S=4 T=200 R=4 w=1
    python benchmarks/bench_intervene.py --memory --json   # also S=20, T=1000: peak RSS of rollout + intervene

Figures:
- limit_steps_per_s: physics only, `mujoco.rollout` of the same model from the recorded states with zero
  controls, the env's frame skip per env step, one thread per core.
- xneuron_steps_per_s: branch env-steps (S R N (w+1)) per second of wall time in `intervene`.
- naive_s_per_intervention: the paper's protocol, rerunning the episode from reset to t0 + w with one env and
  a batch-1 policy for each intervention, timed on a subset of neurons.
- ratio_to_limit, speedup_vs_naive, xneuron_s_per_intervention, and peak RSS of this process and its children.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from xneuron_cli.intervene import intervene
from xneuron_cli.rollout import rollout
from xneuron_cli.session import open_from_store
from xneuron_cli.store import Store

ROOT = Path(__file__).resolve().parents[1]
ANT = ROOT.parent / "shared" / "external-policies" / "pd_sac_ant.npz"
ENV, KWARGS = "gym:Ant-v4", {"use_contact_forces": True}


def physics_limit(store: Store, steps_per_rollout: int = 20) -> float:
    """Env-steps per second of bare physics on all cores, from the states the branches start from."""
    env, _ = open_from_store(store)
    model, frame_skip = env.model, env.env.frame_skip
    roll = store.group("rollout")
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    states = []
    for s in range(roll["length"].shape[0]):
        env.reset(int(roll["episode_seeds"][s]))
        for t in range(0, int(roll["length"][s]), 10):
            buf = np.empty(mujoco.mj_stateSize(model, spec))
            mujoco.mj_getState(model, env.data, buf, spec)
            states.append(buf)
            for k in range(min(10, int(roll["length"][s]) - t)):
                env.step(roll["actions"][s, t + k])
    initial = np.stack(states)
    control = np.zeros((len(initial), steps_per_rollout * frame_skip, model.nu))
    datas = [mujoco.MjData(model) for _ in range(os.cpu_count() or 1)]
    mj_rollout.rollout(model, datas, initial, control)  # warm-up
    start = time.perf_counter()
    mj_rollout.rollout(model, datas, initial, control)
    return len(initial) * steps_per_rollout / (time.perf_counter() - start)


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


def bench(episodes: int, steps: int, repeats: int, window: int, workers: int, naive_neurons: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(Path(tmp) / "bench")
        t = time.perf_counter()
        rollout(store, ENV, str(ANT), episodes, steps, seed=0, env_kwargs=KWARGS, workers=workers)
        rollout_s = time.perf_counter() - t
        t = time.perf_counter()
        intervene(store, window=window, repeats=repeats, workers=workers)
        wall = time.perf_counter() - t
        n = store.group("rollout")["activations"].shape[2]
        interventions = episodes * repeats * n
        xneuron_sps = interventions * (window + 1) / wall
        limit = physics_limit(store)
        naive = naive_seconds(store, naive_neurons)
        per = wall / interventions
        return {
            "env": ENV, "policy": ANT.name, "neurons": n, "S": episodes, "T": steps, "R": repeats, "w": window,
            "workers": workers, "rollout_s": rollout_s, "intervene_s": wall,
            "limit_steps_per_s": limit, "xneuron_steps_per_s": xneuron_sps,
            "naive_s_per_intervention": naive, "xneuron_s_per_intervention": per,
            "ratio_to_limit": xneuron_sps / limit, "speedup_vs_naive": naive / per,
            "peak_rss_mb": peak_rss_mb(),
        }  # fmt: skip


def memory(workers: int) -> dict:
    """Peak RSS of rollout + intervene at S=20, T=1000 (streamed to the store one unit at a time)."""
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(Path(tmp) / "mem")
        rollout(store, ENV, str(ANT), 20, 1000, seed=0, env_kwargs=KWARGS, workers=workers)
        intervene(store, window=1, repeats=1, workers=workers)
        return {"S": 20, "T": 1000, "R": 1, "w": 1, "workers": workers, "peak_rss_mb": peak_rss_mb()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--memory", action="store_true", help="also measure S=20, T=1000")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--window", type=int, default=1)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--naive-neurons", type=int, default=4)
    args = parser.parse_args()
    result = bench(args.episodes, args.steps, args.repeats, args.window, args.workers, args.naive_neurons)
    if args.memory:
        result["memory"] = memory(args.workers)
    print(json.dumps(result, indent=2) if args.json else "\n".join(f"{k}: {v}" for k, v in result.items()))


if __name__ == "__main__":
    main()
