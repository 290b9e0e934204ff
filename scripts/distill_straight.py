"""Teach the mirror student a straight start-up: DAgger from the student steered by the privileged planner.

Run as PYTHONPATH=. .venv/bin/python scripts/distill_straight.py --rounds R --episodes E --out runs/ant-mirror-straight.zip
(docs/distill-notes.md, "A straight start-up exists").

The teacher is the frozen student (checkpoints/ant-mirror-distilled.zip) with, in the first ``--startup`` steps of an
episode, the twin offset that ``scripts/straight_startup.plan`` picks every ``--hold`` steps to keep the walk on its
initial heading's line (the start's own frame: the policy cannot see the reset's yaw, so the world's line would be
noise to it); after the start-up the teacher is the student alone. Round 0 rolls out the teacher, later rounds
the learner (the tied mirror-equivariant actor, started from the student's weights), labelling every visited
state with the teacher's action there. After each round the learner is fitted (MSE of its deterministic action,
Adam ``--lr``) on everything gathered, saved to ``--out`` and measured: ``evaluate`` (10 seeds) and the course's
original row (first checkpoint, 10 episodes, world frame as Table I has it).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch.nn.utils import parametrize

from scripts.course_first_checkpoint import first_checkpoint
from scripts.distill_mirror import fit
from scripts.finetune_mirror import load_student
from scripts.straight_startup import offset, plan
from xneuron_cli.config import CourseRun
from xneuron_cli.envs import make_env
from xneuron_cli.sim.pair import fit_policy
from xneuron_cli.training.locomotion import build_model, evaluate, save_actor

ENV, STUDENT = "gym:xneuron/AntBodyFrame-v0", Path("checkpoints/ant-mirror-distilled.zip")


def episode(env, teacher, act, seed: int, steps: int, startup: int, hold: int, horizon: int, execute_teacher: bool):
    """One episode of ``act`` (or of the teacher itself), its observations and the teacher's action on each."""
    obs = env.reset(seed)
    start, yaw0 = env.root_position(), env.root_yaw()
    observations, labels, value = [], [], 0.0
    for t in range(steps):
        if t < startup and t % hold == 0:
            value = plan(env, teacher, obs, hold, horizon, start, yaw0)
        label = teacher.act(obs, offset(len(teacher.neuron_names), value) if t < startup else None)[0]
        observations.append(obs)
        labels.append(label)
        obs, _, done, _ = env.step(label if execute_teacher else act(obs))
        if done:
            break
    return np.asarray(observations, np.float32), np.asarray(labels, np.float32)


def measure(path: Path, course_episodes: int) -> dict:
    ev = evaluate(str(path), ENV, episodes=10)
    reached, falls = first_checkpoint(str(path), CourseRun(episodes=course_episodes))
    return {"speed": ev["mean_forward_speed"], "falls": ev["falls"], "mean_return": ev["mean_return"],
            "first_checkpoint": reached, "course_falls": falls}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=4, help="DAgger rounds; round 0 rolls out the teacher")
    parser.add_argument("--episodes", type=int, default=30, help="episodes per round")
    parser.add_argument("--steps", type=int, default=200, help="steps per episode (the start-up, then the gait)")
    parser.add_argument("--startup", type=int, default=100, help="steps the planner steers the teacher")
    parser.add_argument("--hold", type=int, default=5)
    parser.add_argument("--horizon", type=int, default=40)
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--course-episodes", type=int, default=10)
    parser.add_argument("--out", type=Path, default=Path("runs/ant-mirror-straight.zip"))
    parser.add_argument("--resume", action="store_true",
                        help="continue: the learner from --out, the data from --out's .npz, rounds numbered on")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    env = make_env(ENV, {})
    teacher = fit_policy(env, str(STUDENT))
    model = build_model("sac", ENV, {}, args.seed, 1000, mirror=True)
    load_student(model, args.out if args.resume else STUDENT, None)
    data_path = args.out.with_suffix(".npz")
    actor = model.policy.actor
    optimiser = torch.optim.Adam(actor.parameters(), lr=args.lr)

    def learner(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad(), parametrize.cached():
            return actor(torch.as_tensor(obs, dtype=torch.float32)[None], deterministic=True)[0].numpy()

    data_obs, data_act, first = np.zeros((0, 26), np.float32), np.zeros((0, 8), np.float32), 0
    if args.resume:
        saved = np.load(data_path)
        data_obs, data_act, first = saved["obs"], saved["act"], int(saved["rounds"])
    print(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}}), flush=True)
    for round_ in range(first, first + args.rounds):
        begin = time.perf_counter()
        for e in range(args.episodes):
            seed = 1_000_000 * (args.seed + 1) + 1000 * round_ + e  # not the evaluate or course seeds
            o, a = episode(env, teacher, learner, seed, args.steps, args.startup, args.hold, args.horizon, round_ == 0)
            data_obs, data_act = np.concatenate([data_obs, o]), np.concatenate([data_act, a])
        collected = time.perf_counter() - begin
        actor.train()
        loss = fit(actor, data_obs, data_act, args.epochs, optimiser)
        actor.eval()
        save_actor(model, args.out)
        np.savez(data_path, obs=data_obs, act=data_act, rounds=round_ + 1)
        row = {"round": round_, "data": len(data_obs), "mse": round(loss, 5), "collect_s": round(collected),
               "fit_s": round(time.perf_counter() - begin - collected), **measure(args.out, args.course_episodes)}
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
