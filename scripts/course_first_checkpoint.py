"""How often a body-frame Ant policy, unedited, reaches the course's first checkpoint, on three sets of episodes.

Run as PYTHONPATH=. .venv/bin/python scripts/course_first_checkpoint.py POLICY [POLICY ...] (docs/distill-notes.md).

The course's original row (no commands) on ``CourseRun(episodes=10, seed=0)`` (the default course episodes),
``seed=7`` (the ant-bodyframe suite's) and 20 episodes of ``seed=1``: the episodes whose torso comes within 1.5 m
of (8, 0), and the falls.
"""

import sys

from xneuron_cli.config import CourseRun
from xneuron_cli.experiments.course import course

ENV = "gym:xneuron/AntBodyFrame-v0"


def first_checkpoint(path: str, run: CourseRun) -> tuple[int, int]:
    """The course's original row of a policy file: episodes that reach the first checkpoint, and falls."""
    row = course(path, {"original": None}, run, env=ENV)[0]
    return sum(e["checkpoints"] >= 1 for e in row["per_episode"]), row["falls"]


if __name__ == "__main__":
    for path in sys.argv[1:]:
        for seed, n in [(0, 10), (7, 10), (1, 20)]:
            reached, falls = first_checkpoint(path, CourseRun(episodes=n, seed=seed))
            print(f"{path} course seed {seed}: first checkpoint {reached}/{n}, falls {falls}", flush=True)
