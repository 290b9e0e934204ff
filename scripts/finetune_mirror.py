"""Fine-tune the distilled mirror-equivariant Ant actor with SAC on a reward that punishes turning.

The distilled student (``scripts/distill_mirror.py``) walks fast but settles on a heading 10-40 deg off in its
first ~50 steps, and its body-frame observation cannot tell it to turn back. This continues it as SAC (the tied
actor of ``training/mirror.py``, the mirrored replay buffer, as ``xneuron train --mirror``), on env kwargs that
cost yaw rate, without letting random critics wreck the actor first:

1. the student's weights go into the tied actor (its saved weights are already projected, so writing them as the
   unconstrained ``.original`` tensors reproduces it: checked on 100 observations); its log-std head, never
   trained by behaviour cloning, is set to a constant ``--log-std``;
2. the replay buffer is filled with the student's own (stochastic) actions, not SB3's uniform random warm-up;
3. the critics alone are trained ``--critic-steps`` gradient steps (actor frozen), the entropy coefficient fixed;
4. then plain SAC, evaluated every ``--eval-every`` steps (speed, falls, course first-checkpoint count) and
   checkpointed (model + buffer) every ``--checkpoint-every``; SIGTERM or Ctrl-C stops it after a checkpoint.

    PYTHONPATH=. nice -n 19 .venv/bin/python scripts/finetune_mirror.py --steps 300000   # then, to continue:
    PYTHONPATH=. nice -n 19 .venv/bin/python scripts/finetune_mirror.py --steps 300000 --resume
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
import signal
import time
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import SAC

from xneuron_cli.config import CourseRun
from xneuron_cli.experiments.course import course
from xneuron_cli.policies import load_policy
from xneuron_cli.training.locomotion import _interrupt, _load_or_build, _save_checkpoint, evaluate, save_actor

ENV = "gym:xneuron/AntBodyFrame-v0"


class FinetuneSAC(SAC):
    """SAC whose actor has its own learning rate (SB3 resets every optimiser to one schedule in each ``train``) and,
    with ``bc_weight`` > 0, an anchor: after every SAC gradient step, one actor step on ``bc_weight`` times the
    squared distance of its deterministic action to the student's, on the same number of replay states."""

    actor_lr = 3e-4
    bc_weight = 0.0
    anchor = None  # the student's deterministic action, a function of an observation batch (torch)
    bc_optimizer = None  # the anchor's own Adam (``--bc-lr``), else it shares the actor's

    def _update_learning_rate(self, optimizers) -> None:
        super()._update_learning_rate(optimizers)
        for group in self.actor.optimizer.param_groups:
            group["lr"] = self.actor_lr

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "anchor", "bc_losses", "bc_optimizer"]  # a loaded Policy does not pickle

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        super().train(gradient_steps, batch_size)
        if not self.bc_weight or self.anchor is None or not next(self.actor.parameters()).requires_grad:
            return
        for _ in range(gradient_steps):
            obs = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env).observations
            with torch.no_grad():
                target = self.anchor(obs)
            loss = self.bc_weight * torch.mean((self.actor(obs, deterministic=True) - target) ** 2)
            optimiser = self.bc_optimizer or self.actor.optimizer
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            self.bc_losses.append(loss.item())


def configure(model: SAC, args: argparse.Namespace) -> SAC:
    """Actor learning rate, fixed entropy coefficient, and the policy's own actions from the first step."""
    model.__class__ = FinetuneSAC
    model.actor_lr = args.actor_lr
    model.ent_coef, model.ent_coef_optimizer, model.log_ent_coef = args.ent_coef, None, None
    model.ent_coef_tensor = torch.tensor(args.ent_coef)
    model.learning_starts = 0
    model.bc_weight, model.bc_losses = args.bc_weight, []
    if args.bc_weight:  # the anchor: the student as saved, a frozen copy of the weights it starts from
        student = load_policy(str(args.student), -np.ones(8), np.ones(8))
        model.anchor = lambda obs: torch.as_tensor(student.act(obs.numpy())[0])
        if args.bc_lr:  # its own Adam: the anchor pulls back at its own rate, whatever SAC's gradient scale
            model.bc_optimizer = torch.optim.Adam(model.actor.parameters(), lr=args.bc_lr)
    return model


def load_student(model: SAC, path: Path, log_std: float | None) -> None:
    """The saved plain-MLP actor's weights into the tied actor: each saved ``W`` already satisfies
    ``P_out W P_in = W``, so as the unconstrained ``V`` it projects to itself."""
    saved = torch.load(io.BytesIO(zipfile.ZipFile(path).read("policy.pth")))
    state = {}
    for key, value in saved.items():
        module, name = key.rsplit(".", 1)
        state[f"{module}.parametrizations.{name}.original"] = value
    missing, unexpected = model.policy.load_state_dict(state, strict=False)
    assert not unexpected and all(k.startswith(("critic.", "critic_target.")) for k in missing), (missing, unexpected)
    if log_std is not None:  # behaviour cloning never trained it: a constant, equivariant (mirror-invariant) log std
        with torch.no_grad():
            model.actor.log_std.parametrizations.weight.original.zero_()
            model.actor.log_std.parametrizations.bias.original.fill_(log_std)


def check_student(model: SAC, path: Path, n: int = 100) -> float:
    """Largest |tied actor - saved actor| deterministic action over ``n`` observations of a student rollout."""
    plain = load_policy(str(path), -np.ones(8), np.ones(8))
    env, obs_list = gym.make("xneuron/AntBodyFrame-v0"), []
    obs, _ = env.reset(seed=0)
    for _ in range(n):
        obs_list.append(obs)
        obs, _, terminated, truncated, _ = env.step(plain.act(obs)[0])
        if terminated or truncated:
            obs, _ = env.reset(seed=len(obs_list))
    env.close()
    x = np.asarray(obs_list, np.float32)
    with torch.no_grad():
        tied = model.actor(torch.as_tensor(x), deterministic=True).numpy()
    return float(np.abs(tied - plain.act(x)[0]).max())


def measure(model: SAC, args: argparse.Namespace, start: float) -> dict:
    """Save the actor (``--out`` and a copy per step) and measure it as the pipeline loads it."""
    save_actor(model, args.out)
    step = int(model.num_timesteps)
    shutil.copy(args.out, args.checkpoints / "actors" / f"{step}.zip")
    ev = evaluate(str(args.out), ENV, episodes=args.eval_episodes)
    row = {"steps": step, "wall_seconds": round(time.perf_counter() - start, 1), "speed": ev["mean_forward_speed"],
           "falls": ev["falls"], "episodes": args.eval_episodes, "mean_return": ev["mean_return"]}  # fmt: skip
    if model.bc_losses:  # set by configure
        row["bc_loss"] = round(float(np.mean(model.bc_losses[-1000:])), 5)
    if args.course_episodes:
        c = course(str(args.out), {"original": None}, CourseRun(episodes=args.course_episodes), env=ENV)[0]
        row["course"] = {"first_checkpoint": sum(e["checkpoints"] >= 1 for e in c["per_episode"]),
                         "episodes": args.course_episodes, "falls": c["falls"],
                         "final_xy": [[round(float(v), 1) for v in p[-1]] for p in c["paths"]]}  # fmt: skip
    print(json.dumps(row), flush=True)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--student", type=Path, default=Path("runs/ant-mirror-nearest-r5.zip"))
    parser.add_argument("--env-kwargs", type=json.loads, default={"yaw_rate_cost_weight": 1.0},
                        help="training reward (JSON); evaluation always uses the env's defaults")  # fmt: skip
    parser.add_argument("--steps", type=int, default=300_000, help="SAC env steps after the fill (total over resumes)")
    parser.add_argument("--fill", type=int, default=10_000, help="env steps of student actions put in the buffer first")
    parser.add_argument("--critic-steps", type=int, default=5_000, help="critic-only gradient steps, actor frozen")
    parser.add_argument("--actor-lr", type=float, default=3e-4)
    parser.add_argument("--ent-coef", type=float, default=0.01)
    parser.add_argument("--log-std", type=float, default=-2.0, help="initial constant log std of the actor")
    parser.add_argument("--eval-every", type=int, default=10_000)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--course-episodes", type=int, default=10, help="0: skip the course")
    parser.add_argument("--checkpoint-every", type=int, default=20_000)
    parser.add_argument("--bc-weight", type=float, default=0.0,
                        help="anchor the actor to the student: an extra actor step on this times the squared action "
                        "distance after each SAC step (0: plain SAC)")
    parser.add_argument("--bc-lr", type=float, default=None,
                        help="the anchor's own Adam learning rate (default: its steps share the actor's optimiser)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/ant-mirror-finetune.zip"))
    parser.add_argument("--checkpoints", type=Path, default=Path("runs/checkpoints/ant-mirror-finetune"))
    parser.add_argument("--resume", action="store_true", help="continue from --checkpoints' last.zip + buffer")
    args = parser.parse_args()
    torch.set_num_threads(1)
    start = time.perf_counter()
    buffer_steps = args.fill + args.steps
    model = configure(_load_or_build("sac", ENV, args.env_kwargs, args.seed, buffer_steps,
                                     args.checkpoints if args.resume else None, mirror=True), args)  # fmt: skip
    run(model, args, start)


def run(model: SAC, args: argparse.Namespace, start: float) -> None:
    """Steps 1-4 of the module docstring on a configured model (the first two skipped with ``args.resume``), then a
    last checkpoint; SIGTERM stops it there."""
    (args.checkpoints / "actors").mkdir(parents=True, exist_ok=True)
    print(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}}), flush=True)
    signal.signal(signal.SIGTERM, _interrupt)  # raises KeyboardInterrupt: caught below, then a checkpoint
    try:
        if not args.resume:
            load_student(model, args.student, args.log_std)
            print(json.dumps({"weight_check_max_abs_error": check_student(model, args.student)}), flush=True)
            model.gradient_steps = 0  # collect only
            model.learn(args.fill, progress_bar=False)
            model.gradient_steps = 1
            actor = list(model.actor.parameters())
            for p in actor:
                p.requires_grad_(False)
            model.train(gradient_steps=args.critic_steps, batch_size=model.batch_size)
            for p in actor:
                p.requires_grad_(True)
            seconds = round(time.perf_counter() - start, 1)
            print(json.dumps({"filled": args.fill, "critic_steps": args.critic_steps, "wall_seconds": seconds}), flush=True)  # fmt: skip
            measure(model, args, start)
        end = args.fill + args.steps
        while model.num_timesteps < end:
            chunk = min(args.eval_every - model.num_timesteps % args.eval_every, end - model.num_timesteps)
            model.learn(chunk, reset_num_timesteps=False, progress_bar=False)
            if model.num_timesteps % args.checkpoint_every == 0 or model.num_timesteps >= end:
                _save_checkpoint(model, args.checkpoints)
            measure(model, args, start)
    except KeyboardInterrupt:
        print(json.dumps({"interrupted_at": int(model.num_timesteps)}), flush=True)
    _save_checkpoint(model, args.checkpoints)
    print(json.dumps({"checkpoint": str(args.checkpoints), "steps": int(model.num_timesteps)}), flush=True)


if __name__ == "__main__":
    main()
