"""Train the bundled ``metadrive-like`` driving policy (SB3 PPO) and measure it.

    python -m xneuron_cli.cli.train_driver --steps N --seed K --out PATH.zip [--eval-episodes E]

Mild setting: traffic density drawn from {0, 1} per episode, no obstacles. Writes the SB3 ``.zip`` and, next
to it, a ``.json`` with the command, steps, seed, wall time and the measured evaluation at density 0 and 1
(deterministic action, seeds 1000..1000+E-1).
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

TRAIN_DENSITIES = (0, 1)
EVAL_SEED0 = 1000
POLICY_KWARGS_DOC = "net_arch=dict(pi=[128,128], vf=[128,128]), activation_fn=Tanh, log_std_init=-1"


class MildTraffic(gym.Wrapper):
    """Draws the traffic density for each episode from ``densities`` (seeded, so training is repeatable)."""

    def __init__(self, env: gym.Env, densities: Sequence[int], seed: int) -> None:
        super().__init__(env)
        self.densities = tuple(densities)
        self.rng = np.random.default_rng(seed)

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict]:
        self.env.unwrapped.configure({"density": int(self.rng.choice(self.densities))})
        return self.env.reset(**kwargs)


def _make_training_env(rank: int, seed: int):
    def build() -> gym.Env:
        from stable_baselines3.common.monitor import Monitor

        from xneuron_cli.envs.driving import make_env

        return Monitor(MildTraffic(make_env(density=0, obstacles=0), TRAIN_DENSITIES, seed * 1000 + rank))

    return build


def train(steps: int, seed: int, n_envs: int = 4, subproc: bool = False) -> Any:
    """PPO on the mild setting; deterministic given the seed (single-threaded torch, seeded envs)."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import HumanOutputFormat, Logger
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    torch.set_num_threads(1)
    fns = [_make_training_env(rank, seed) for rank in range(n_envs)]
    venv = SubprocVecEnv(fns, start_method="fork") if subproc else DummyVecEnv(fns)
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=1024,
        batch_size=256,
        n_epochs=10,
        learning_rate=3e-4,
        gamma=0.99,
        gae_lambda=0.95,
        clip_range=0.2,
        ent_coef=0.0,
        policy_kwargs={
            "net_arch": {"pi": [128, 128], "vf": [128, 128]},
            "activation_fn": torch.nn.Tanh,
            "log_std_init": -1.0,
        },
        seed=seed,
        device="cpu",
        verbose=1,
    )
    model.set_logger(Logger(folder=None, output_formats=[HumanOutputFormat(sys.stdout)]))  # no /tmp/SB3-* folder
    model.learn(total_timesteps=steps, progress_bar=False)
    venv.close()
    return model


def evaluate(model_path: str | Path, density: int, seeds: Sequence[int], max_steps: int = 800) -> dict:
    """Deterministic-action episodes at ``density`` (no obstacles), one per seed; means over episodes.

    ``lane_changes`` counts the ego's own lane changes (see the env's hysteresis rule); ``speed`` is the
    mean ego speed over each episode's steps.
    """
    import torch
    from stable_baselines3 import PPO

    from xneuron_cli.envs.driving import make_env

    torch.set_num_threads(1)
    model = PPO.load(str(model_path), device="cpu")
    env = make_env(density=density, obstacles=0, max_steps=max_steps)
    episodes = [_episode(model, env, int(seed)) for seed in seeds]
    env.close()
    means = {key: float(np.mean([e[key] for e in episodes])) for key in episodes[0]}
    return {
        "density": int(density),
        "seeds": [int(s) for s in seeds],
        "episodes": len(episodes),
        "success_rate": means["success"],
        "mean_return": means["return"],
        "mean_cost": means["cost"],
        "mean_speed": means["speed"],
        "mean_lane_changes": means["lane_changes"],
        "mean_crashes": means["crashes"],
        "off_road_rate": means["off_road"],
        "mean_steps": means["steps"],
    }


def _episode(model: Any, env: Any, seed: int) -> dict:
    obs, _ = env.reset(seed=seed)
    total, speeds, info = 0.0, [], {}
    while True:
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, info = env.step(action)
        total += float(reward)
        speeds.append(info["speed"])
        if terminated or truncated:
            break
    return {
        "success": float(info["success"]),
        "return": total,
        "cost": float(info["total_cost"]),
        "speed": float(np.mean(speeds)),
        "lane_changes": float(info["lane_changes"]),
        "crashes": float(info["crashes"]),
        "off_road": float(info["off_road"]),
        "steps": float(len(speeds)),
    }


def train_and_measure(steps: int, seed: int, out: Path, eval_episodes: int = 20, envs: int = 4, subproc: bool = False,
                      command: str = "") -> dict:  # fmt: skip
    """Train, save ``out`` (.zip) and, beside it, the ``.json`` report (``command`` is what made it); returns the report."""
    out = out if out.suffix == ".zip" else out.with_suffix(".zip")
    out.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    model = train(steps, seed, n_envs=envs, subproc=subproc)
    train_seconds = time.perf_counter() - start
    model.save(str(out))
    seeds = list(range(EVAL_SEED0, EVAL_SEED0 + eval_episodes))
    evaluation = {f"density_{d}": evaluate(out, d, seeds) for d in (0, 1)}
    report = {
        "command": command,
        "steps": steps,
        "seed": seed,
        "envs": envs,
        "vec_env": "SubprocVecEnv" if subproc else "DummyVecEnv",
        "algorithm": "stable-baselines3 PPO MlpPolicy, " + POLICY_KWARGS_DOC,
        "train_densities": list(TRAIN_DENSITIES),
        "obstacles": 0,
        "train_wall_seconds": round(train_seconds, 1),
        "wall_seconds": round(time.perf_counter() - start, 1),
        "zip_bytes": out.stat().st_size,
        "evaluation": evaluation,
    }
    out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
    return report
