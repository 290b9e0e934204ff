"""Diagnostics for docs/distill-notes.md: run as PYTHONPATH=. .venv/bin/python scripts/<this file> POLICY..."""
import sys, numpy as np, torch
torch.set_num_threads(1)
from xneuron_cli.config import CourseRun
from xneuron_cli.experiments.course import course
for p in sys.argv[1:]:
    row = course(p, {"original": None}, CourseRun(episodes=10, checkpoints=[(1000.0, 0.0)]), env="gym:xneuron/AntBodyFrame-v0")[0]
    print(p)
    for path in row["paths"]:
        ang = lambda t: round(float(np.degrees(np.arctan2(*(path[min(t, len(path)-1)] - path[0])[::-1]))))
        d = np.linalg.norm(path - path[0], axis=1); k = int(np.argmax(d > 8)) if (d > 8).any() else -1
        print("  bearing of displacement at step 50/100/200/400/1000:", [ang(t) for t in (50, 100, 200, 400, 1000)], "lateral y when 8 m away: %.1f" % path[k, 1], "step", k)
