"""How often a body-frame Ant policy, unedited, reaches the course's first checkpoint (docs/distill-notes.md).

Run as PYTHONPATH=. .venv/bin/python scripts/course_first_checkpoint.py POLICY [POLICY ...] [--fresh N]

The course's original row (no commands) on ``CourseRun(episodes=10, seed=0)`` (the default course episodes),
``seed=7`` (the ant-bodyframe suite's) and 20 episodes of ``seed=1``: the episodes whose torso comes within 1.5 m
of (8, 0) on the way out (within the first 200 steps, 10 s; at the issue's slowest 1.5 m/s, 8 m takes 107), at any
time in the course's 1000 steps (the course scorer's count: a walker that curves round can pass the point late),
and the falls. ``--fresh N`` also scores N episodes from seed 100 (none of the above, none the ES runs trained
or validated on) with a 95% bootstrap interval on the on-the-way-out share. ``--reset-noise S`` runs the env with
Ant's ``reset_noise_scale`` S (default 0.1).
"""

import argparse

import numpy as np

from xneuron_cli.config import CourseRun
from xneuron_cli.experiments.course import course
from xneuron_cli.experiments.stats import bootstrap_mean

ENV = "gym:xneuron/AntBodyFrame-v0"
OUT_BY = 200
SETS = [(0, 10), (7, 10), (1, 20)]  # (CourseRun seed, episodes): the three sets of episodes


def first_checkpoint(path: str, run: CourseRun, env_kwargs: dict | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """Per episode of the course's original row: reached (8, 0) within ``OUT_BY`` steps, reached it at all; falls."""
    row = course(path, {"original": None}, run, env=ENV, env_kwargs=env_kwargs)[0]
    at = np.array([e["reached_at"][0] if e["reached_at"] else np.inf for e in row["per_episode"]])
    return at <= OUT_BY, np.isfinite(at), row["falls"]


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("policies", nargs="+")
    p.add_argument("--fresh", type=int, default=0, help="episodes from seed 100 for a rate with an interval")
    p.add_argument("--reset-noise", type=float, default=None, help="the env's reset_noise_scale (Ant's default 0.1)")
    args = p.parse_args()
    kwargs = {} if args.reset_noise is None else {"reset_noise_scale": args.reset_noise}
    for path in args.policies:
        for seed, n in SETS:
            out, ever, falls = first_checkpoint(path, CourseRun(episodes=n, seed=seed), kwargs)
            print(f"{path} course seed {seed}: first checkpoint on the way out {out.sum()}/{n}, "
                  f"at any time {ever.sum()}/{n}, falls {falls}", flush=True)  # fmt: skip
        if args.fresh:
            out, ever, falls = first_checkpoint(path, CourseRun(episodes=args.fresh, seed=100), kwargs)
            share = bootstrap_mean([out.astype(float)])
            print(f"{path} {args.fresh} fresh episodes (seed 100): on the way out {out.sum()} = {share['mean']:.2f} "
                  f"[{share['low']:.2f}, {share['high']:.2f}], at any time {ever.sum()}, falls {falls}", flush=True)  # fmt: skip
