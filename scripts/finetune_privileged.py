"""Fine-tune the mirror student with SAC whose critics see the start's frame: an asymmetric actor-critic.

Run as PYTHONPATH=. .venv/bin/python scripts/finetune_privileged.py --steps 50000 --bc-weight 1000 (docs/distill-notes.md).

Why: the student's miss of the first checkpoint is set in its first 30 steps, and a planner that sees how far the
walk is off its start's line straightens it with small edits, and an MLP on the body-frame observation does not
predict its corrections (scripts/startup_predictable.py). A cost on that offset is no function of what the actor
sees, nor, in ``finetune_mirror.py``, of what its critics see, which may be why a heading cost there was not
learned. Here the critics also see :data:`PRIVILEGED` (Pinto et al. 2018): the torso's lateral offset from the line
along its initial heading, the sine and cosine of its turn since reset, and the step count up to ``--cost-steps``.
The actor still sees the 26 body-frame floats only (its features extractor drops the rest), so the saved actor is
the usual plain MLP on ``xneuron/AntBodyFrame-v0``. The training reward is the env's minus ``--lateral-cost`` times
that offset (m, at most 1 a step, so no step's reward goes negative) in the first ``--cost-steps`` steps.

Everything else is ``finetune_mirror.py``'s (the student's weights into the tied actor, the buffer filled with its
own actions, critic-only steps, the behaviour-cloning anchor, evaluation and checkpoints); SIGTERM stops it after a
checkpoint.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from gymnasium.spaces import Box
from stable_baselines3 import SAC
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import DummyVecEnv

import scripts.finetune_mirror as fm
import xneuron_cli.envs  # noqa: F401  (registers xneuron/AntBodyFrame-v0)
from xneuron_cli.envs.mujoco.ant_bodyframe import MIRROR_ACTION, MIRROR_OBSERVATION, OBSERVATION_SIZE, heading
from xneuron_cli.training.locomotion import save_actor
from xneuron_cli.training.mirror import MirrorReplayBuffer, MirrorSACPolicy

#: What the critics see beyond the body frame, and how the mirror (y -> -y) acts on it.
PRIVILEGED = ("lateral offset / 5 m", "sin turn", "cos turn", "step / cost steps")
MIRROR_FULL = (tuple(MIRROR_OBSERVATION[0]) + tuple(range(OBSERVATION_SIZE, OBSERVATION_SIZE + 4)),
               tuple(MIRROR_OBSERVATION[1]) + (-1.0, -1.0, 1.0, 1.0))  # fmt: skip
BODY_SPACE = Box(-np.inf, np.inf, (OBSERVATION_SIZE,), np.float64)


class StartFrame(gym.Wrapper):
    """The body-frame Ant with :data:`PRIVILEGED` appended and the lateral cost taken off the reward."""

    def __init__(self, env: gym.Env, lateral_cost: float, cost_steps: int) -> None:
        super().__init__(env)
        self.lateral_cost, self.cost_steps = lateral_cost, cost_steps
        self.observation_space = Box(-np.inf, np.inf, (OBSERVATION_SIZE + len(PRIVILEGED),), np.float64)

    def _frame(self) -> tuple[float, float]:
        data = self.env.unwrapped.data
        d = data.qpos[:2] - self.start
        lateral = float(self.axis[0] * d[1] - self.axis[1] * d[0])
        now = heading(data.qpos[3:7])
        return lateral, float(np.arctan2(self.axis[0] * now[1] - self.axis[1] * now[0], self.axis @ now))

    def _observe(self, obs: np.ndarray, lateral: float, turn: float) -> np.ndarray:
        clock = min(self.t, self.cost_steps) / self.cost_steps
        return np.concatenate([obs, [lateral / 5.0, np.sin(turn), np.cos(turn), clock]])

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        data = self.env.unwrapped.data
        self.start, self.axis, self.t = data.qpos[:2].copy(), heading(data.qpos[3:7]), 0
        return self._observe(obs, *self._frame()), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.t += 1
        lateral, turn = self._frame()
        if self.t <= self.cost_steps:
            reward -= min(self.lateral_cost * abs(lateral), 1.0)
        return self._observe(obs, lateral, turn), reward, terminated, truncated, info


class BodyOnly(BaseFeaturesExtractor):
    """The actor's features: the 26 body-frame floats, the privileged ones dropped."""

    def __init__(self, observation_space: Box) -> None:
        super().__init__(observation_space, OBSERVATION_SIZE)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return observations[..., :OBSERVATION_SIZE]


class PrivilegedCriticPolicy(MirrorSACPolicy):
    """The tied mirror actor on the body frame; the critics (SAC's own, not shared) on everything."""

    def make_actor(self, features_extractor=None):
        return super().make_actor(BodyOnly(self.observation_space))


def build(args: argparse.Namespace) -> SAC:
    venv = DummyVecEnv([lambda: Monitor(StartFrame(gym.make("xneuron/AntBodyFrame-v0"), args.lateral_cost, args.cost_steps))])
    kwargs = {"net_arch": [256, 256], "activation_fn": torch.nn.Tanh, "observation_mirror": MIRROR_OBSERVATION,
              "action_mirror": MIRROR_ACTION}  # fmt: skip
    return SAC(PrivilegedCriticPolicy, venv, buffer_size=2 * (args.fill + args.steps), learning_starts=0, policy_kwargs=kwargs,
               replay_buffer_class=MirrorReplayBuffer, seed=args.seed, device="cpu", verbose=0,
               replay_buffer_kwargs={"observation_mirror": MIRROR_FULL, "action_mirror": MIRROR_ACTION})  # fmt: skip


def save_body_actor(model: SAC, path: Path) -> None:
    """``save_actor`` as the actor sees the env: a plain MLP on the 26 body-frame floats."""
    full = model.observation_space
    model.observation_space = BODY_SPACE
    try:
        save_actor(model, path)
    finally:
        model.observation_space = full


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--student", type=Path, default=Path("checkpoints/ant-mirror-distilled.zip"))
    parser.add_argument("--lateral-cost", type=float, default=0.3, help="per m of lateral offset, per step")
    parser.add_argument("--cost-steps", type=int, default=100, help="the first steps of an episode the cost acts in")
    parser.add_argument("--steps", type=int, default=50_000)
    parser.add_argument("--fill", type=int, default=10_000)
    parser.add_argument("--critic-steps", type=int, default=20_000)
    parser.add_argument("--actor-lr", type=float, default=1e-5)
    parser.add_argument("--ent-coef", type=float, default=0.01)
    parser.add_argument("--log-std", type=float, default=-2.0)
    parser.add_argument("--bc-weight", type=float, default=1000.0)
    parser.add_argument("--bc-lr", type=float, default=None)
    parser.add_argument("--eval-every", type=int, default=10_000)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--course-episodes", type=int, default=10)
    parser.add_argument("--checkpoint-every", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/ant-mirror-privileged.zip"))
    parser.add_argument("--checkpoints", type=Path, default=Path("runs/checkpoints/ant-mirror-privileged"))
    parser.set_defaults(resume=False)  # finetune_mirror.run's warm-up always runs: no resume here
    args = parser.parse_args()
    torch.set_num_threads(1)
    start = time.perf_counter()
    fm.save_actor = save_body_actor  # what finetune_mirror.measure saves and measures
    model = fm.configure(build(args), args)
    student = fm.load_policy(str(args.student), -np.ones(8), np.ones(8))
    model.anchor = lambda obs: torch.as_tensor(student.act(obs[:, :OBSERVATION_SIZE].numpy())[0])
    fm.run(model, args, start)


if __name__ == "__main__":
    main()
