"""How well the sparse autoencoders of `xneuron features` fit a policy's recorded activations, and what they cost.

    python benchmarks/bench_features.py --policy ant-bodyframe --env gym:xneuron/AntBodyFrame-v0 --episodes 6

One rollout (``--episodes`` of 200 steps, seed 0), then ``features`` at each ``--settings`` pair EXPANSION:K on a
copy of it; one JSON line each: the wall time, the live units, and each layer's explained variance, mean L0 and dead
features (``FeaturesInfo.layers``).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from xneuron_cli.config import FeaturesConfig, RolloutConfig
from xneuron_cli.method.features import features
from xneuron_cli.method.rollout import rollout
from xneuron_cli.store import Store


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", required=True)
    parser.add_argument("--env", required=True)
    parser.add_argument("--env-kwargs", default="{}")
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--settings", default="4:8,2:8,4:16", help="EXPANSION:K pairs")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        recorded = Store(Path(tmp) / "rollout")
        rollout(recorded, RolloutConfig(env=args.env, env_kwargs=json.loads(args.env_kwargs), episodes=args.episodes, steps=200, seed=0), args.policy)
        for pair in args.settings.split(","):
            expansion, k = map(int, pair.split(":"))
            store = Store(Path(tmp) / f"e{expansion}k{k}")
            store.copy_step(recorded, "rollout")
            start = time.perf_counter()
            info = features(store, FeaturesConfig(expansion=expansion, k=k))
            print(json.dumps({"policy": args.policy, "expansion": expansion, "k": k, "seconds": round(time.perf_counter() - start, 1),
                              "units": len(info.unit_names), "layers": info.layers}), flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
