"""How good and how cheap the screen of `intervene --screen K` is, against the full intervention of the same rollout.

    python benchmarks/bench_screen.py --policy halfcheetah-forward --env gym:HalfCheetah-v5 --json
    python benchmarks/bench_screen.py --policy xneuron_cli/policies/data/halfcheetah-wide.zip --env gym:HalfCheetah-v5 --screen 128

One rollout (S episodes of T steps, seed 0), intervened twice from copies of it: in full (every neuron branched), and
screened with ``--screen K`` (``--screen-check`` more at random). Figures:
- full_s, screened_s, speedup: wall time of the two intervene calls (workers 1, the same machine, one after the other);
- spearman_all: rank correlation of the screen's estimated I_n with the exact I_n of the full run, over every neuron;
- recall_top10 (by K in ``--ks``): the share of the exact top-10 neurons (by I_n) inside the screen's top K;
- k_for_recall_0.9: the smallest K in ``--ks`` with recall_top10 >= 0.9;
- located: for each target (``--targets``), the X-neuron locate finds on the full run, its rank in the screen's
  I_n ordering, the X-neuron locate finds on the screened store (the same one, or not), and, as the control, the
  one it finds on a full run from other moments (intervene seed 1: how stable the exact answer is itself);
- with ``--aim``, the screen is also given the targets (``screen_targets``: each one's first
  ``--screen-per-target`` candidates by the screen are branched too), as ``evaluate``'s screened rows do;
- stored: what the screened store says of itself (``screen_quality``: from its own check sample only).
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from xneuron_cli.config import InterveneConfig, LocateConfig, RolloutConfig, load_target
from xneuron_cli.method.effects import effect, impact
from xneuron_cli.method.interpret import interpret
from xneuron_cli.method.intervene import intervene
from xneuron_cli.method.locate import locate
from xneuron_cli.method.rollout import rollout
from xneuron_cli.method.screen import spearman
from xneuron_cli.sim.units import Runtime
from xneuron_cli.store import Store
from xneuron_cli.store.records import InterveneInfo


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def bench(policy: str, env: str, env_kwargs: dict, episodes: int, steps: int, repeats: int, window: int, screen: int,
          per_direction: int, check: int, ks: list[int], targets: list[str], aim: bool = False, per_target: int = 16) -> dict:  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        full = Store(Path(tmp) / "full")
        rollout(full, RolloutConfig(env=env, env_kwargs=env_kwargs, episodes=episodes, steps=steps, seed=0), policy)
        shutil.copytree(full.path, Path(tmp) / "screened")
        shutil.copytree(full.path, Path(tmp) / "other")
        screened, other = Store(Path(tmp) / "screened"), Store(Path(tmp) / "other")
        plain = InterveneConfig(window=window, repeats=repeats)
        aimed = {"screen_targets": targets, "screen_per_target": per_target} if aim else {}
        screening = InterveneConfig(window=window, repeats=repeats, screen=screen, screen_per_direction=per_direction, screen_check=check, **aimed)
        full_s = timed(lambda: intervene(full, plain, Runtime(workers=1)))
        screened_s = timed(lambda: intervene(screened, screening, Runtime(workers=1)))
        if targets:
            intervene(other, plain.model_copy(update={"seed": 1}), Runtime(workers=1))
            interpret(other)
        exact = impact(effect(full.read("intervene", "delta")))
        estimate = impact(effect(screened.read("intervene", "screen")))
        order = np.argsort(-estimate, kind="stable")
        best = np.argsort(-exact, kind="stable")[:10]
        recall = {k: float(np.isin(best, order[:k]).mean()) for k in ks}
        interpret(full)
        interpret(screened)
        located = {}
        for name in targets:
            target = load_target(name)
            truth = locate(full, target, LocateConfig(top=1)).candidates[0]
            got = locate(screened, target, LocateConfig(top=1)).candidates[0]
            control = locate(other, target, LocateConfig(top=1)).candidates[0]
            located[target.name] = {"full": truth["neuron"], "screen_rank_of_full": int(np.flatnonzero(order == truth["index"])[0]) + 1,
                                    "screened": got["neuron"], "same": got["index"] == truth["index"],
                                    "other_moments": control["neuron"], "same_other_moments": control["index"] == truth["index"]}  # fmt: skip
        n = len(exact)
        return {
            "policy": policy, "env": env, "neurons": n, "episodes": episodes, "steps": steps, "repeats": repeats, "window": window,
            "screen": screen, "screen_per_direction": per_direction, "screen_check": check, "aimed": aim, "screen_per_target": per_target if aim else None,
            "located_same": sum(v["same"] for v in located.values()), "located_same_other_moments": sum(v["same_other_moments"] for v in located.values()), "branched": len(InterveneInfo.read(screened).branched), "full_s": round(full_s, 2), "screened_s": round(screened_s, 2),
            "speedup": round(full_s / screened_s, 2), "spearman_all": round(spearman(estimate, exact), 4),
            "recall_top10": recall, "k_for_recall_0.9": next((k for k in sorted(ks) if recall[k] >= 0.9), None),
            "located": located, "stored": InterveneInfo.read(screened).screen_quality,
        }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", required=True)
    parser.add_argument("--env", required=True)
    parser.add_argument("--env-kwargs", default="{}")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--window", type=int, default=1)
    parser.add_argument("--screen", type=int, default=64)
    parser.add_argument("--screen-per-direction", type=int, default=4)
    parser.add_argument("--screen-check", type=int, default=32)
    parser.add_argument("--ks", default="8,16,32,64,128,256")
    parser.add_argument("--targets", default="", help="comma-separated target names or files to locate on both stores")
    parser.add_argument("--aim", action="store_true", help="give the targets to the screen too (screen_targets)")
    parser.add_argument("--screen-per-target", type=int, default=16)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    result = bench(args.policy, args.env, json.loads(args.env_kwargs), args.episodes, args.steps, args.repeats, args.window,
                   args.screen, args.screen_per_direction, args.screen_check, [int(k) for k in args.ks.split(",")], [t for t in args.targets.split(",") if t],
                   args.aim, args.screen_per_target)  # fmt: skip
    print(json.dumps(result, indent=2) if args.json else result)


if __name__ == "__main__":
    main()
