"""Diagnostics for docs/distill-notes.md: run as PYTHONPATH=. .venv/bin/python scripts/distill_diagnose.py POLICY

On 5,000 states each of the teacher's (ant-bodyframe) and the student's (POLICY) own walks: how far the student's
action is from the teacher's, how asymmetric the teacher is (t(o) against M t(M o), M the mirror) and how far the
student is from the symmetrised teacher.
"""

import sys

import gymnasium as gym
import numpy as np
import torch
from distill_mirror import rollout  # a sibling script: python puts scripts/ on the path

import xneuron_cli.envs  # noqa: F401  (registers xneuron/AntBodyFrame-v0)
from xneuron_cli.envs.mujoco.ant_bodyframe import MIRROR_ACTION, MIRROR_OBSERVATION
from xneuron_cli.policies import load_policy
from xneuron_cli.training.mirror import apply


def main() -> None:
    torch.set_num_threads(1)
    low, high = -np.ones(8), np.ones(8)
    teacher, student = load_policy("ant-bodyframe", low, high), load_policy(sys.argv[1], low, high)
    env, rng = gym.make("xneuron/AntBodyFrame-v0"), np.random.default_rng(0)
    for name, walker in (("teacher", teacher), ("student", student)):
        obs, _ = rollout(env, lambda o, w=walker: w.act(o)[0], 5000, 777, 0.0, rng)
        ta, sa = teacher.act(obs)[0], student.act(obs)[0]
        tm = apply(MIRROR_ACTION, teacher.act(apply(MIRROR_OBSERVATION, obs))[0])  # M t(M o)
        print(f"{name} states: student-vs-teacher mse {((sa - ta) ** 2).mean():.4f} | teacher asymmetry "
              f"mse(t(o), M t(Mo))/4 {((ta - tm) ** 2).mean() / 4:.4f} | mse(student, symmetrised teacher) "
              f"{((sa - (ta + tm) / 2) ** 2).mean():.4f}")  # fmt: skip


if __name__ == "__main__":
    main()
