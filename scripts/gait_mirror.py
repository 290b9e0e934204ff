"""Is a body-frame Ant's gait its own mirror image? (docs/distill-notes.md, "Two start-ups")

Run as PYTHONPATH=. .venv/bin/python scripts/gait_mirror.py POLICY [--episodes N]

Over steps 100-300 of N fresh episodes (seed 100): the rms distance (rad) between the mirrored joint angles M q(t)
and the joint angles q(t + k) a shift k later, and that of q(t) to q(t + k). A mirror-symmetric gait has the first
near 0 at k = 0; one that is its mirror half a period on (a trot whose diagonals swap under the mirror) at half
the period, where the second comes back down. Neither: the gait has a mirror twin, another gait.
"""

import argparse

import numpy as np
import torch

from xneuron_cli.envs import make_env
from xneuron_cli.envs.mujoco.ant_bodyframe import MIRROR_OBSERVATION
from xneuron_cli.method.rollout import episode_seed
from xneuron_cli.sim.pair import fit_policy
from xneuron_cli.training.mirror import apply

ENV, JOINTS, SHIFTS = "gym:xneuron/AntBodyFrame-v0", slice(10, 18), range(20)  # the 8 joint angles in the observation


def main() -> None:
    torch.set_num_threads(1)
    p = argparse.ArgumentParser()
    p.add_argument("policy")
    p.add_argument("--episodes", type=int, default=3)
    a = p.parse_args()
    env = make_env(ENV, {})
    pol = fit_policy(env, a.policy)
    for e in range(a.episodes):
        obs, seen = env.reset(episode_seed(100, e)), []
        for _ in range(300):
            obs, _, done, _ = env.step(pol.act(obs)[0])
            if done:
                break
            seen.append(obs)
        if len(seen) < 300:
            print(f"episode {e}: fell at step {len(seen) + 1}")
            continue
        q = np.array(seen)[100:]
        mq = apply(MIRROR_OBSERVATION, q)
        to_mirror = [np.sqrt(((mq[: len(q) - k, JOINTS] - q[k:, JOINTS]) ** 2).mean()) for k in SHIFTS]
        to_self = [np.sqrt(((q[: len(q) - k, JOINTS] - q[k:, JOINTS]) ** 2).mean()) for k in SHIFTS]
        print(f"episode {e}, shift k = 0..{SHIFTS[-1]}:\n  |M q(t) - q(t+k)| {np.round(to_mirror, 2)}"
              f"\n  |q(t) - q(t+k)|   {np.round(to_self, 2)}")  # fmt: skip
    env.close()


if __name__ == "__main__":
    main()
