"""Is there a straight start-up near the mirror student's gait? A privileged planner on its twin turn neurons.

Run as PYTHONPATH=. .venv/bin/python scripts/straight_startup.py [--until T] [--hold H] [--horizon P] (docs/distill-notes.md).

The student (checkpoints/ant-mirror-distilled.zip) takes a bearing of up to 40 deg in its first ~30 steps and
mostly walks on at it; feedback rules on its twin turn neurons (0:181 left, 0:53 right; scripts/heading_hold.py) did not straighten
it at speed. This asks the stronger question, with the simulator as a model: every ``hold`` steps up to step
``until``, try each offset of :data:`VALUES` on one twin (positive: 0:181, negative: 0:53) for ``hold`` steps, then
the student alone up to ``horizon`` steps, from a snapshot of the real state; keep the offset whose branch ends
nearest the course's line y = 0 (its y extrapolated along its last second of travel to x = 8 m, or where it ends
if beyond; world coordinates, as ``course`` has them), a fall counting as worst. After ``until`` the student walks alone to step 400.

``--local`` plans instead for the line ahead of the torso as it is at each plan, and ``--curve`` for the branch
whose path bends least: both use only what the policy could know from its observation.

If this privileged planner reaches the first checkpoint (within 1.5 m of (8, 0)) in 8 of 10 course episodes at
walking speed, a straight start-up exists near the student's actions and could be distilled into it; if not, the
twins cannot make one.
"""

import argparse

import numpy as np
import torch

from xneuron_cli.config import CourseRun
from xneuron_cli.envs import make_env
from xneuron_cli.method.rollout import episode_seed
from xneuron_cli.sim.pair import fit_policy

torch.set_num_threads(1)
ENV, POLICY, LEFT, RIGHT, DT = "gym:xneuron/AntBodyFrame-v0", "checkpoints/ant-mirror-distilled.zip", 181, 53, 0.05
VALUES = (-12.0, -8.0, -5.0, -3.0, -1.5, 0.0, 1.5, 3.0, 5.0, 8.0, 12.0)


def offset(width: int, value: float) -> np.ndarray:
    """The twin edit for a signed value: positive raises 0:181 (left), negative 0:53 (right)."""
    out = np.zeros(width, np.float32)
    out[LEFT if value > 0 else RIGHT] = abs(value)
    return out


def local(xy: np.ndarray, start: np.ndarray | None, yaw0: float) -> np.ndarray:
    """A world (x, y) in the start's frame (x along the initial heading), or as it is with no ``start``."""
    if start is None:
        return np.asarray(xy, float)
    d, c, s = np.asarray(xy) - start, np.cos(yaw0), np.sin(yaw0)
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])


def miss(path: np.ndarray) -> float:
    """How far from the straight line at x = 8 m (or the end, if beyond) the branch's last second of travel points."""
    end, back = path[-1], path[max(0, len(path) - 21)]
    step = end - back
    if step[0] <= 1e-3:
        return abs(end[1]) + 10.0  # not going forward: worse than any forward branch
    ahead = max(8.0 - end[0], 0.0)
    return abs(end[1] + ahead * step[1] / step[0])


def bend(path: np.ndarray, here: np.ndarray) -> float:
    """How much the branch's path turns (rad): its second half's direction against its first half's, less a small
    bonus per metre covered (so that slowing down is not the way to turn less). Needs only the state now."""
    mid = len(path) // 2
    first, second = path[mid - 1] - here, path[-1] - path[mid - 1]
    turn = np.angle(np.exp(1j * (np.arctan2(second[1], second[0]) - np.arctan2(first[1], first[0]))))
    return abs(float(turn)) - 0.05 * float(np.linalg.norm(path[-1] - here))


def plan(env, policy, obs, hold: int, horizon: int, start: np.ndarray | None = None, yaw0: float = 0.0,
         curve: bool = False) -> float:  # fmt: skip
    """The offset among :data:`VALUES` whose branch from here misses the line least (the real state is restored).
    The line is the course's y = 0, or with ``start`` the initial heading's line through it; with ``curve``, the
    branch that bends least (:func:`bend`), which depends on the state now only."""
    here = env.root_position()
    state, width, best = env.snapshot(), len(policy.neuron_names), (np.inf, 0.0)
    for value in VALUES:
        env.restore(state)
        o, path, fell = obs, [], False
        for k in range(horizon):
            o, _, done, _ = env.step(policy.act(o, offset(width, value) if k < hold else None)[0])
            path.append(local(env.root_position(), start, yaw0))
            if done:
                fell = True
                break
        how = bend(np.array(path), here) if curve else miss(np.array(path))
        score = np.inf if fell else how + 0.01 * abs(value)  # ties: the smaller edit
        best = min(best, (score, value))
    env.restore(state)
    return best[1]


def episode(env, policy, seed: int, until: int, hold: int, horizon: int, local_frame: bool = False, curve: bool = False,
            steps: int = 400) -> dict:  # fmt: skip
    obs = env.reset(seed)
    path, fell, values, value, yaw0 = [env.root_position()], False, [], 0.0, env.root_yaw()
    for t in range(steps):
        if t < until and t % hold == 0:
            here = (env.root_position(), env.root_yaw()) if local_frame else (None, 0.0)
            value = plan(env, policy, obs, hold, horizon, *here, curve=curve)
            values.append(value)
        edit = offset(len(policy.neuron_names), value) if t < until else None
        obs, _, done, _ = env.step(policy.act(obs, edit)[0])
        path.append(env.root_position())
        if done:
            fell = True
            break
    xy = np.array(path)
    passed = bool((np.linalg.norm(xy - [8.0, 0.0], axis=1) < 1.5).any())
    d = xy - xy[0]
    bearing = lambda t: float(np.degrees(np.arctan2(d[min(t, len(d) - 1), 1], d[min(t, len(d) - 1), 0])))
    return {"passed": passed, "fell": fell, "speed": float(xy[-1, 0] / (DT * (len(xy) - 1))), "bearing": bearing(100),
            "bearing30": bearing(30), "yaw0": float(np.degrees(yaw0)), "mean_abs_edit": float(np.mean(np.abs(values))) if values else 0.0}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--until", type=int, default=150, help="plan up to this step, then the student alone")
    parser.add_argument("--hold", type=int, default=5, help="steps each planned offset is held (and between plans)")
    parser.add_argument("--horizon", type=int, default=40, help="steps each candidate branch runs")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0, help="CourseRun's seed: 0 the course's episodes")
    parser.add_argument("--local", action="store_true", help="plan each time for the line ahead of the torso as it is then "
                        "(what the policy can see), not the course's")
    parser.add_argument("--curve", action="store_true", help="plan for the branch that bends least (the state now only)")
    args = parser.parse_args()
    env, run = make_env(ENV, {}), CourseRun(episodes=args.episodes, seed=args.seed)
    policy = fit_policy(env, POLICY)
    rows = [episode(env, policy, episode_seed(run.seed, e), args.until, args.hold, args.horizon, args.local, args.curve) for e in range(run.episodes)]
    print(f"{'local ' if args.local else ''}{'curve ' if args.curve else ''}until {args.until} hold {args.hold} horizon {args.horizon} (seed {args.seed}): first checkpoint "
          f"{sum(r['passed'] for r in rows)}/{len(rows)}, falls {sum(r['fell'] for r in rows)}, speed "
          f"{np.mean([r['speed'] for r in rows]):.2f} m/s, mean |edit| {np.mean([r['mean_abs_edit'] for r in rows]):.1f}, "
          f"bearing at step 100 {[round(r['bearing']) for r in rows]}", flush=True)
    print(f"  bearing at step 30 {[round(r['bearing30']) for r in rows]}; the reset's yaw {[round(r['yaw0'], 1) for r in rows]}")


if __name__ == "__main__":
    main()
