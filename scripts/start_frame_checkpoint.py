"""Is the first-checkpoint miss the reset's unseen yaw? (docs/distill-notes.md, "Not the reset's unseen yaw".)

Run as PYTHONPATH=. .venv/bin/python scripts/start_frame_checkpoint.py POLICY [POLICY ...]

On the course's three sets (seeds 0, 7: 10 episodes; seed 1: 20), the original row's torso path is scored twice
against (8, 0) within 1.5 m in 1000 steps: in the world frame (as the course does) and in each episode's start
frame (the path moved to start at the origin and turned by minus the reset's yaw, which a body-frame policy
cannot see). Also prints the reset yaws' range.
"""

import sys

import numpy as np
from course_first_checkpoint import ENV, SETS

from xneuron_cli.config import CourseRun
from xneuron_cli.envs import make_env
from xneuron_cli.experiments.course import course_episode, passed_checkpoints
from xneuron_cli.method.rollout import episode_seed
from xneuron_cli.sim.pair import fit_policy

if __name__ == "__main__":
    for path in sys.argv[1:]:
        sim = make_env(ENV, {})
        pol = fit_policy(sim, path)
        world = start = 0
        yaws = []
        for seed, n in SETS:
            run = CourseRun(episodes=n, seed=seed, checkpoints=[(8.0, 0.0), (1000.0, 0.0)])
            for e in range(n):
                s = episode_seed(seed, e)
                sim.reset(s)
                y0, p0 = sim.root_yaw(), sim.root_position()
                xy = course_episode(sim, pol, None, s, run)["path"]
                c, si = np.cos(y0), np.sin(y0)
                own = (xy - p0) @ np.array([[c, -si], [si, c]])  # row vectors turned by -y0
                world += bool(passed_checkpoints(xy, run.checkpoints[:1], run.radius))  # the course scorer's rule
                start += bool(passed_checkpoints(own, run.checkpoints[:1], run.radius))
                yaws.append(np.degrees(y0))
        sim.close()
        total = sum(n for _, n in SETS)
        print(f"{path}: world frame {world}/{total}, start frame {start}/{total}; reset yaw {min(yaws):.1f} to {max(yaws):.1f} deg,"
              f" mean |.| {np.mean(np.abs(yaws)):.1f}", flush=True)  # fmt: skip
