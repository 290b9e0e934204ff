"""How fast `interpret`, `locate` and `dissect` are on a wide policy: a synthetic 4,096-neuron store.

    python benchmarks/bench_analysis.py --json            # N=4096 (2 x 2048), M=15, S=4, R=4, T=200

The store is written through the real layout (`Store.begin`/`array`/`complete`, the rollout arrays made by
`rollout._arrays`, chunked one episode per chunk; `intervene/delta` chunked one (episode, moment) per chunk),
with random activations, attributes and deltas: the analysis steps do not care where the numbers came from,
only how many there are. Each step is timed from a cold start (`force=True`), including its store reads and
writes, plus `interpret.table` (what `xneuron interpret` prints) and `locate --neurons 4`.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from xneuron_cli.baselines.dissect import dissect
from xneuron_cli.config import InterveneConfig, LocateConfig, RolloutConfig, Target, validated
from xneuron_cli.method.interpret import interpret, table
from xneuron_cli.method.locate import locate
from xneuron_cli.method.rollout import _arrays
from xneuron_cli.neurons import neuron_names
from xneuron_cli.sim.units import Runtime
from xneuron_cli.store import Store

ATTRIBUTES = ["vel_x", "vel_y", "vel_z", "ang_vel_x", "ang_vel_y", "ang_vel_z", "height", "roll", "pitch"] + [
    f"qpos.joint{k}" for k in range(6)
]


def synthetic_store(path: Path, layers: list[int], episodes: int, steps: int, repeats: int, seed: int = 0) -> Store:
    """A complete rollout + intervene of random numbers, in the layout the real steps write."""
    rng = np.random.default_rng(seed)
    n, m = sum(layers), len(ATTRIBUTES)
    store = Store(path)
    sizes = SimpleNamespace(attribute_names=ATTRIBUTES, observation_size=17, n_neurons=n, act_size=6)  # shapes only
    config = validated(RolloutConfig, env="gym:Walker2d-v5", episodes=episodes, steps=steps)
    group, _ = store.begin("rollout", config.stored("synthetic"))
    group.attrs.update({"env": "gym:Walker2d-v5", "attribute_names": ATTRIBUTES, "attribute_units": [""] * m,
                        "neuron_names": neuron_names(layers), "layer_sizes": layers, "policy": "synthetic"})  # fmt: skip
    arrays = _arrays(store, group, sizes, sizes, episodes, steps)
    for s in range(episodes):
        arrays["activations"][s] = np.tanh(rng.normal(size=(steps, n))).astype(np.float32)
        arrays["attributes"][s] = rng.normal(size=(steps, m))
        arrays["length"][s], arrays["done"][s] = steps, True
    store.complete("rollout", mean_abs_activation=0.5)
    inter, _ = store.begin("intervene", validated(InterveneConfig, repeats=repeats).model_dump())
    delta = store.array(inter, "delta", (episodes, repeats, n, m), (1, 1, n, m), "float64", np.nan)
    for s in range(episodes):
        for r in range(repeats):
            # a few neurons with a strong, selective effect, the rest weak and mixed (as real policies look)
            d = rng.normal(scale=0.01, size=(n, m))
            d[rng.choice(n, 64, replace=False), rng.integers(0, m, 64)] += 1.0
            delta[s, r] = d
    store.complete("intervene", magnitude=5.0, episodes_used=episodes)
    return store


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def bench(layers: list[int], episodes: int, steps: int, repeats: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        store = synthetic_store(Path(tmp) / "wide", layers, episodes, steps, repeats)
        target = Target(name="speed_up", delta={"vel_x": 1.0, "pitch": -0.1})
        result = {
            "neurons": sum(layers), "attributes": len(ATTRIBUTES), "S": episodes, "R": repeats, "T": steps,
            "interpret_s": timed(lambda: interpret(store, Runtime(force=True))),
            "interpret_table_s": timed(lambda: table(store)),
            "locate_s": timed(lambda: locate(store, target, runtime=Runtime(force=True))),
            "locate_set4_s": timed(lambda: locate(store, Target(name="set4", delta=target.delta), LocateConfig(neurons=4), Runtime(force=True))),
            "dissect_s": timed(lambda: dissect(store, runtime=Runtime(force=True))),
        }  # fmt: skip
        result["interpret_plus_locate_s"] = result["interpret_s"] + result["interpret_table_s"] + result["locate_s"]
        result["load"] = ", ".join(f"{x:.2f}" for x in os.getloadavg())
        return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--layers", type=int, nargs="+", default=[2048, 2048])
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=4)
    args = parser.parse_args()
    result = bench(args.layers, args.episodes, args.steps, args.repeats)
    print(json.dumps(result, indent=2) if args.json else "\n".join(f"{k}: {v}" for k, v in result.items()))


if __name__ == "__main__":
    main()
