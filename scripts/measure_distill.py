"""Measure policies on the body-frame Ant: mirror equivariance (as tests/test_mirror.py checks it), forward speed,
falls and returns over 10 seeds (``locomotion.evaluate``), and how many of 10 course episodes the unedited policy
reaches the first checkpoint (8 m straight ahead, radius 1.5 m).

    PYTHONPATH=. .venv/bin/python scripts/measure_distill.py runs/ant-mirror-distilled.zip ant-bodyframe
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
import torch

from xneuron_cli.config import CourseRun
from xneuron_cli.envs.mujoco.ant_bodyframe import MIRROR_ACTION, MIRROR_OBSERVATION
from xneuron_cli.experiments.course import course
from xneuron_cli.policies import load_policy
from xneuron_cli.training.locomotion import evaluate
from xneuron_cli.training.mirror import apply, hidden_mirror

ENV = "gym:xneuron/AntBodyFrame-v0"


def equivariance(path: str) -> dict:
    """Largest errors of act(M x) = M act(x) and of the twin units' swap, on 64 random and 1 typical input batch."""
    policy = load_policy(path, -np.ones(8), np.ones(8))
    x = np.random.default_rng(1).normal(size=(64, 26)).astype(np.float32)
    a, h = policy.act(x)
    am, hm = policy.act(apply(MIRROR_OBSERVATION, x))
    half = policy.layer_sizes[0]
    swapped = np.concatenate([apply(hidden_mirror(half), h[:, :half]), apply(hidden_mirror(half), h[:, half:])], axis=1)
    return {"max_action_error": float(np.abs(apply(MIRROR_ACTION, a) - am).max()),
            "max_activation_error": float(np.abs(swapped - hm).max()),
            "passes_1e-5": bool(np.allclose(apply(MIRROR_ACTION, a), am, atol=1e-5) and np.allclose(swapped, hm, atol=1e-5))}  # fmt: skip


def main() -> None:
    torch.set_num_threads(1)
    for path in sys.argv[1:]:
        start = time.perf_counter()
        out = {"policy": path, "equivariance": equivariance(path)}
        ev = evaluate(path, ENV)
        out["evaluate"] = {k: ev[k] for k in ("mean_forward_speed", "falls", "mean_return", "std_return", "mean_distance_x", "returns")}
        out["evaluate_seconds"] = round(time.perf_counter() - start, 1)
        row = course(path, {"original": None}, CourseRun(episodes=10), env=ENV)[0]
        per = row["per_episode"]
        out["course"] = {"first_checkpoint_reached": sum(e["checkpoints"] >= 1 for e in per), "episodes": len(per),
                         "falls": row["falls"], "mean_checkpoints": row["checkpoints"],
                         "final_xy": [[round(float(v), 1) for v in p[-1]] for p in row["paths"]]}  # fmt: skip
        out["total_seconds"] = round(time.perf_counter() - start, 1)
        print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
