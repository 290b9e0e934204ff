"""How much the batched edit search saves: the grid's closed-loop evaluations as one lockstep batch, against the
same evaluations run one branch at a time.

    python benchmarks/bench_edit_search.py --json     # gym:Ant-v4, pd_sac_ant.npz, 4 episodes, a 150-step sustained edit

A run store of 4 episodes x 200 steps (seed 0) is recorded and intervened on (w = 1, 4 moments), the
slow-down target ``{speed: -2.0}`` located, and its top candidate's search round 1 (the grid: 8 values and
the estimate, each on the 4 tuning episodes, the edit held for steps 50-199) evaluated twice per round:
batched (``EditRunner(batched=True)``: 36 branches stepped together) and one at a time (``batched=False``:
36 single branches, batch-1 forwards). The two give the same bits (checked here too). Each of ``--rounds``
rounds times both; the median round is reported, with every round's figures and the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from xneuron_cli.config import InterveneConfig, LocateConfig, RolloutConfig, Target
from xneuron_cli.method.edit import neuron_candidate
from xneuron_cli.method.effects import target_vector
from xneuron_cli.method.interpret import interpret
from xneuron_cli.method.intervene import intervene
from xneuron_cli.method.locate import locate
from xneuron_cli.method.rollout import rollout
from xneuron_cli.method.runner import EditRunner
from xneuron_cli.method.search import grid
from xneuron_cli.sim.pair import open_from_store
from xneuron_cli.store import Store

ROOT = Path(__file__).resolve().parents[1]
ANT = ROOT.parent / "shared" / "external-policies" / "pd_sac_ant.npz"
TARGET = Target(name="slow_down", delta={"speed": -2.0})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    load_start = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(Path(tmp) / "ant")
        rollout(store, RolloutConfig(env="gym:Ant-v4", env_kwargs={"use_contact_forces": True}, episodes=4, steps=200, seed=0), str(ANT))
        intervene(store, InterveneConfig(window=1, repeats=4))
        interpret(store)
        located = locate(store, TARGET, LocateConfig(top=1))
        vector = target_vector(TARGET, store.group("rollout").attrs["attribute_names"], "gym:Ant-v4")
        cand = neuron_candidate(store, located["candidates"][0]["index"], vector, 1)
        values = grid(cand.bound, cand.sign) + [cand.estimate]
        env, policy = open_from_store(store)
        rounds = []
        try:
            runners = {b: EditRunner.from_rollout(env, policy, store.group("rollout"), [0, 1, 2, 3], 50, 150, cand.direction, batched=b)
                       for b in (True, False)}  # fmt: skip
            for _ in range(args.rounds):
                times, results = {}, {}
                for batched, runner in runners.items():
                    start = time.perf_counter()
                    results[batched] = runner.evaluate(values)
                    times[batched] = time.perf_counter() - start
                same = all(np.array_equal(a.traces, b.traces) for a, b in zip(results[True], results[False]))
                rounds.append({"batched_s": round(times[True], 2), "one_at_a_time_s": round(times[False], 2),
                               "speedup": round(times[False] / times[True], 2), "bit_identical": same})  # fmt: skip
        finally:
            env.close()
    branches = len(values) * 4
    median = sorted(rounds, key=lambda r: r["speedup"])[len(rounds) // 2]
    report = {
        "env": "gym:Ant-v4", "policy": ANT.name, "neuron": cand.name, "values": len(values), "episodes": 4, "edit_steps": 150,
        "branches": branches, "branch_env_steps": branches * 150, **median,
        "batched_env_steps_per_s": round(branches * 150 / median["batched_s"]),
        "one_at_a_time_env_steps_per_s": round(branches * 150 / median["one_at_a_time_s"]),
        "rounds": rounds, "threads": len(os.sched_getaffinity(0)), "load_start": round(load_start, 2), "load_end": round(os.getloadavg()[0], 2),
    }  # fmt: skip
    print(json.dumps(report, indent=2) if args.json else "\n".join(f"{k}: {v}" for k, v in report.items()))


if __name__ == "__main__":
    main()
