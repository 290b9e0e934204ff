"""What the store's durable writes cost: rollout and intervene with every file fsynced and renamed into place
(``DurableStore``), against zarr's own local store (a rename, no fsync), on the same run.

    python benchmarks/bench_store.py --json    # gym:Ant-v4, pd_sac_ant.npz, S=4 T=200 R=4 w=1, 3 rounds each
    python benchmarks/bench_store.py --unit-writes --json   # only intervene's own writes, timed alone

Each round records the run into a fresh temporary store with each store class in turn (alternating, so a
drifting machine load hits both alike) and times ``rollout`` and ``intervene``; the median round is reported.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from zarr.storage import LocalStore

import xneuron_cli.store.zarr_store as store_module
from xneuron_cli.config import InterveneConfig, RolloutConfig
from xneuron_cli.method.intervene import intervene
from xneuron_cli.method.rollout import rollout
from xneuron_cli.store.zarr_store import DurableStore, Store

ROOT = Path(__file__).resolve().parents[1]
ANT = ROOT.parent / "shared" / "external-policies" / "pd_sac_ant.npz"


def one(durable: bool, tmp: Path) -> dict:
    store_module.DurableStore = DurableStore if durable else _Plain
    try:
        store = Store(tmp / ("durable" if durable else "plain"))
        start = time.perf_counter()
        rollout(store, RolloutConfig(env="gym:Ant-v4", env_kwargs={"use_contact_forces": True}, episodes=4, steps=200, seed=0), str(ANT))
        middle = time.perf_counter()
        intervene(store, InterveneConfig(window=1, repeats=4))
        end = time.perf_counter()
    finally:
        store_module.DurableStore = DurableStore
    files = sum(1 for p in (tmp / ("durable" if durable else "plain")).rglob("*") if p.is_file())
    return {"rollout_s": round(middle - start, 2), "intervene_s": round(end - middle, 2), "files": files}


def unit_writes(tmp: Path, units: tuple[int, int] = (4, 4), neurons: int = 512, attributes: int = 12) -> float:
    """Seconds for intervene's writes of S x R units alone (each unit's delta, t0 and done mark, as intervene
    writes them into a durable store), without any branching: what overlapping them could save at most."""
    store = Store(tmp / "writes")
    s_count, repeats = units
    with store.writing("intervene"):
        group, _ = store.begin("intervene", {"benchmark": "unit writes"})
        delta = store.array(group, "delta", (s_count, repeats, neurons, attributes), (1, 1, neurons, attributes), "float64", float("nan"))
        t0 = store.array(group, "t0", (s_count, repeats), (1, 1), "int64", -1)
        done = store.array(group, "done", (s_count, repeats), (1, 1), "bool", False)
        values = np.random.default_rng(0).normal(size=(neurons, attributes))
        start = time.perf_counter()
        for unit in np.ndindex(s_count, repeats):
            delta[unit], t0[unit], done[unit] = values, 5, True
        return time.perf_counter() - start


class _Plain(LocalStore):
    """zarr's own local store: a temporary file renamed into place, never fsynced."""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--unit-writes", action="store_true", help="only time intervene's writes of 16 units, 3 rounds")
    args = parser.parse_args()
    load = os.getloadavg()[0]
    if args.unit_writes:
        with tempfile.TemporaryDirectory() as tmp:
            seconds = [round(unit_writes(Path(tmp) / str(k)), 3) for k in range(args.rounds)]
        report = {"unit_writes_s": seconds, "units": 16, "load_start": round(load, 2), "load_end": round(os.getloadavg()[0], 2)}
        print(json.dumps(report, indent=2) if args.json else report)
        return
    rounds = []
    for _ in range(args.rounds):
        with tempfile.TemporaryDirectory() as tmp:
            rounds.append({"durable": one(True, Path(tmp)), "plain": one(False, Path(tmp))})
    for r in rounds:
        r["rollout_cost"] = round(r["durable"]["rollout_s"] / r["plain"]["rollout_s"] - 1, 3)
        r["intervene_cost"] = round(r["durable"]["intervene_s"] / r["plain"]["intervene_s"] - 1, 3)
    median = lambda key: sorted(r[key] for r in rounds)[len(rounds) // 2]  # noqa: E731
    report = {"rounds": rounds, "median_rollout_cost": median("rollout_cost"), "median_intervene_cost": median("intervene_cost"),
              "load_start": round(load, 2), "load_end": round(os.getloadavg()[0], 2)}  # fmt: skip
    print(json.dumps(report, indent=2) if args.json else report)


if __name__ == "__main__":
    main()
