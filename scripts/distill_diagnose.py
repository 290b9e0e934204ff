"""Diagnostics for docs/distill-notes.md: run as PYTHONPATH=. .venv/bin/python scripts/<this file> POLICY..."""
import sys, numpy as np, torch, gymnasium as gym
torch.set_num_threads(1)
import xneuron_cli.envs
from xneuron_cli.policies import load_policy
from xneuron_cli.training.mirror import apply
from xneuron_cli.envs.mujoco.ant_bodyframe import MIRROR_ACTION as MA, MIRROR_OBSERVATION as MO
sys.path.insert(0, "scripts"); from distill_mirror import rollout
t = load_policy("ant-bodyframe", -np.ones(8), np.ones(8)); s = load_policy(sys.argv[1], -np.ones(8), np.ones(8))
env = gym.make("xneuron/AntBodyFrame-v0"); rng = np.random.default_rng(0)
for name, pol in (("teacher", t), ("student", s)):
    obs, st = rollout(env, lambda o: pol.act(o)[0], 5000, 777, 0.0, rng)
    ta, sa = t.act(obs)[0], s.act(obs)[0]
    tm = apply(MA, t.act(apply(MO, obs))[0])  # M t(M o)
    print(name, "states: student-vs-teacher mse %.4f | teacher asymmetry mse(t(o), M t(Mo))/4 %.4f | mse(student, symmetrised teacher) %.4f" % (
        ((sa-ta)**2).mean(), ((ta-tm)**2).mean()/4, ((sa-(ta+tm)/2)**2).mean()))
