"""Does the mirror student walk straight when its twin turn neurons hold its heading? (docs/distill-notes.md)

Run as PYTHONPATH=. .venv/bin/python scripts/heading_hold.py MODE GAIN [GAIN ...] on checkpoints/ant-mirror-distilled.zip.

The student turns left when neuron 0:181 is raised and right when its twin 0:53 is (docs/policies.md). A
controller adds ``g * relu(-u)`` to 0:181 and ``g * relu(u)`` to 0:53 at every step, an equivariant rule:

- ``yaw``: u = the torso's yaw rate from the observation (index 9, rad/s): a memoryless rule the policy could learn;
- ``heading``: u = the torso's heading turn since reset (rad), which the policy cannot see (privileged);
- ``travel``: u = the direction of travel (the course commander's, over its last steps) against the initial heading
  (privileged);
- ``crab``: u = the angle of the torso-frame velocity off the torso's axis (observable).

Per gain, over the course's episode seeds (CourseRun()), 400 steps each: episodes whose torso passes within 1.5 m
of (8, 0), falls, the x displacement over the time walked (m/s), and the bearing of the displacement at step 100.
"""

import sys

import numpy as np
import torch

from xneuron_cli.config import CourseRun
from xneuron_cli.envs import make_env
from xneuron_cli.experiments.commanders import travel_heading
from xneuron_cli.method.rollout import episode_seed
from xneuron_cli.sim.pair import fit_policy

torch.set_num_threads(1)
ENV, POLICY, LEFT, RIGHT, YAW_RATE = "gym:xneuron/AntBodyFrame-v0", "checkpoints/ant-mirror-distilled.zip", 181, 53, 9


def signal(mode: str, obs: np.ndarray, env, path: list, yaw0: float) -> float:
    """What the controller holds at 0 (rad or rad/s; positive: the walk bends left)."""
    wrap = lambda a: float(np.angle(np.exp(1j * a)))  # noqa: E731
    if mode == "yaw":
        return float(obs[YAW_RATE])
    if mode == "heading":
        return wrap(env.root_yaw() - yaw0)
    if mode == "travel":
        return wrap(travel_heading(path, env) - yaw0)
    if mode == "crab":  # the body-frame velocity's angle off the torso's axis: observable
        return float(np.arctan2(obs[5], max(obs[4], 0.1)))
    raise SystemExit(f"unknown mode {mode}")


def episode(env, policy, seed: int, mode: str, gain: float, steps: int = 400) -> dict:
    obs = env.reset(seed)
    start, yaw0 = env.root_position(), env.root_yaw()
    path, fell = [start], False
    for _ in range(steps):
        u = signal(mode, obs, env, path, yaw0)
        offset = np.zeros(len(policy.neuron_names), np.float32)
        offset[LEFT], offset[RIGHT] = gain * max(-u, 0.0), gain * max(u, 0.0)
        obs, _, done, _ = env.step(policy.act(obs, offset)[0])
        path.append(env.root_position())
        if done:
            fell = True
            break
    xy = np.array(path) - start
    passed = bool((np.linalg.norm(xy - [8.0, 0.0], axis=1) < 1.5).any())
    bearing = float(np.degrees(np.arctan2(xy[min(100, len(xy) - 1), 1], xy[min(100, len(xy) - 1), 0])))
    return {"passed": passed, "fell": fell, "speed": float(xy[-1, 0] / (0.05 * (len(xy) - 1))), "bearing": bearing}


def main() -> None:
    mode, gains = sys.argv[1], [float(g) for g in sys.argv[2:]]
    env, run = make_env(ENV, {}), CourseRun()
    policy = fit_policy(env, POLICY)
    for gain in gains:
        rows = [episode(env, policy, episode_seed(run.seed, e), mode, gain) for e in range(run.episodes)]
        print(f"{mode} gain {gain:g}: first checkpoint {sum(r['passed'] for r in rows)}/{len(rows)}, falls {sum(r['fell'] for r in rows)}, "
              f"speed {np.mean([r['speed'] for r in rows]):.2f} m/s, bearing at step 100 {[round(r['bearing']) for r in rows]}", flush=True)


if __name__ == "__main__":
    main()
