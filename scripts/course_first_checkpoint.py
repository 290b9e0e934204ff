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

for path in sys.argv[1:]:
    for seed, n in [(0, 10), (7, 10), (1, 20)]:
        c = course(path, {"original": None}, CourseRun(episodes=n, seed=seed), env=ENV)[0]
        reached = sum(e["checkpoints"] >= 1 for e in c["per_episode"])
        print(f"{path} course seed {seed}: first checkpoint {reached}/{n}, falls {c['falls']}", flush=True)
