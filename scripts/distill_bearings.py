"""Where a body-frame Ant walks, unedited (docs/distill-notes.md, "Heading drift" and "On the way out").

Run as PYTHONPATH=. .venv/bin/python scripts/distill_bearings.py POLICY [POLICY ...] [--fresh N]

Without ``--fresh``: the course's 10 default episodes with one far checkpoint (so each runs on), each episode's
bearing of the torso's displacement from its start at steps 50 to 1000, and its lateral y when 8 m away.
With ``--fresh N``: N episodes from seed 100, the spread of the bearing at steps 30 and 70 (the first checkpoint,
8 m ahead, is reached at steps 52-73 when it is) and of the direction walked in steps 70-150 (after it), each as
mean, standard deviation, the share within 10 deg and a histogram in 10-deg bins from -90 to 90; and on the first
100 of those episodes the torso's own turn rate over steps 50-300 (its yaw, not its path): a walker that circles
can still pass 8 m ahead, on an arc begun at an angle. ``--reset-noise S`` runs those fresh episodes with Ant's
``reset_noise_scale`` S (default 0.1); at 0 every episode starts from the same, mirror-symmetric pose.
"""

import argparse

import numpy as np
import torch

from xneuron_cli.config import CourseRun
from xneuron_cli.envs import make_env
from xneuron_cli.experiments.course import course
from xneuron_cli.method.rollout import episode_seed
from xneuron_cli.sim.pair import fit_policy

ENV = "gym:xneuron/AntBodyFrame-v0"


def paths(policy: str, episodes: int, seed: int, steps: int) -> list[np.ndarray]:
    """The torso's xy, per episode of the course's original row, heading for a checkpoint it never reaches."""
    run = CourseRun(episodes=episodes, seed=seed, checkpoints=[(1000.0, 0.0)], max_steps=steps)
    return course(policy, {"original": None}, run, env=ENV)[0]["paths"]


def bearing(step: np.ndarray) -> float:
    """The direction (deg, counter-clockwise from +x) of a planar displacement."""
    return float(np.degrees(np.arctan2(step[1], step[0])))


def per_episode(policy: str) -> None:
    print(policy)
    for path in paths(policy, 10, 0, 1000):
        at = [round(bearing(path[min(t, len(path) - 1)] - path[0])) for t in (50, 100, 200, 400, 1000)]
        d = np.linalg.norm(path - path[0], axis=1)
        k = int(np.argmax(d > 8)) if (d > 8).any() else -1
        print(f"  bearing of displacement at step 50/100/200/400/1000: {at} lateral y when 8 m away: {path[k, 1]:.1f} step {k}")


def walks(policy: str, episodes: int, steps: int = 300,
          env_kwargs: dict | None = None) -> tuple[list[tuple[np.ndarray, np.ndarray]], float]:  # fmt: skip
    """Per fresh episode (seed 100), the torso's xy and yaw (rad) after reset and after each step, to a fall or
    ``steps``; and the env's steps per second."""
    env = make_env(ENV, env_kwargs or {})
    pol, out = fit_policy(env, policy), []
    for e in range(episodes):
        obs = env.reset(episode_seed(100, e))
        xy, yaws = [env.root_position()], [env.root_yaw()]
        for _ in range(steps):
            obs, _, done, _ = env.step(pol.act(obs)[0])
            xy.append(env.root_position())
            yaws.append(env.root_yaw())
            if done:
                break
        out.append((np.array(xy), np.array(yaws)))
    fps = env.real_time_fps()
    env.close()
    return out, fps


def spread(policy: str, episodes: int, env_kwargs: dict | None = None) -> None:
    runs, fps = walks(policy, episodes, env_kwargs=env_kwargs)
    walked = [xy for xy, _ in runs if len(xy) > 150]  # the falls before step 150 left out
    for name, of in [("bearing at step 30", lambda p: p[30] - p[0]), ("bearing at step 70", lambda p: p[70] - p[0]),
                     ("direction of steps 70-150", lambda p: p[150] - p[70])]:  # fmt: skip
        b = np.array([bearing(of(p)) for p in walked])
        hist = np.histogram(b, bins=np.arange(-90, 91, 10))[0]
        print(f"{policy} {name}: n {len(b)} mean {b.mean():+.1f} sd {b.std():.1f} within 10 deg {np.mean(np.abs(b) < 10):.2f}"
              f" hist {' '.join(map(str, hist))}", flush=True)  # fmt: skip
    # the torso's mean turn rate (deg/s) over steps 50-300, on the first 100 episodes that stand for 300 steps
    turned = [np.degrees(np.unwrap(y)) for _, y in runs[:100] if len(y) == 301]
    r = np.array([(t[300] - t[50]) * fps / 250 for t in turned])
    print(f"{policy} turn rate, steps 50-300 (deg/s): n {len(r)} mean |.| {np.abs(r).mean():.1f} sd {r.std():.1f}"
          f" over 5 deg/s {np.mean(np.abs(r) > 5):.2f}", flush=True)  # fmt: skip


if __name__ == "__main__":
    torch.set_num_threads(1)
    p = argparse.ArgumentParser()
    p.add_argument("policies", nargs="+")
    p.add_argument("--fresh", type=int, default=0)
    p.add_argument("--reset-noise", type=float, default=None, help="with --fresh: the env's reset_noise_scale (Ant's 0.1)")
    args = p.parse_args()
    kwargs = {} if args.reset_noise is None else {"reset_noise_scale": args.reset_noise}
    for path in args.policies:
        if not args.fresh:
            per_episode(path)
            continue
        spread(path, args.fresh, kwargs)
