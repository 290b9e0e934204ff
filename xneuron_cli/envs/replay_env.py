"""Envs whose simulator cannot be snapshotted (Box2D, or anything else): branch by exact replay.

The snapshot is the episode's seed and the actions taken since reset; restoring resets a freshly made env
with that seed and replays them (a fresh env, because Box2D keeps world state across resets, so a reused
env does not replay bit for bit). That costs ``t0`` steps per branch (the paper's protocol), but it is exact for any env that is
deterministic given its seed, and it is what lets xneuron run on envs it knows nothing about.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from xneuron_cli.envs.base import Env


class ReplayEnv(Env):
    """Generic gymnasium env: the attributes are the observation's components ``obs[k]``."""

    def __init__(self, factory: Callable[[], Any], name: str) -> None:
        super().__init__(factory(), name)
        self.factory = factory
        self.attribute_names = [f"obs[{k}]" for k in range(self.observation_size)]
        self.attribute_units = ["" for _ in range(self.observation_size)]
        self._seed = 0
        self._actions: list[np.ndarray] = []
        self._obs = np.zeros(self.observation_size, np.float32)

    def reset(self, seed: int) -> np.ndarray:
        self.env.close()
        self.env = self.factory()
        self._seed, self._actions = int(seed), []
        self._obs = super().reset(seed)
        return self._obs

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, dict]:
        self._actions.append(np.array(action, copy=True))
        self._obs, reward, done, info = super().step(action)
        return self._obs, reward, done, info

    def attributes(self) -> np.ndarray:
        return self._obs.astype(np.float64)

    def snapshot(self) -> tuple[int, list[np.ndarray]]:
        return self._seed, list(self._actions)

    def restore(self, state: tuple[int, list[np.ndarray]]) -> None:
        seed, actions = state
        self.reset(seed)
        for action in actions:
            self.step(action)


class Box2DWalkerEnv(ReplayEnv):
    """Box2D walkers (BipedalWalker): attributes of the hull and the leg joints, branched by replay."""

    def __init__(self, factory: Callable[[], Any], name: str) -> None:
        super().__init__(factory, name)
        self.env.reset(seed=0)
        n_joints = len(self.env.unwrapped.joints)
        self.attribute_names = ["vel_x", "vel_y", "ang_vel_z", "height", "pitch", "speed", *[f"qpos.joint{k}" for k in range(n_joints)]]
        self.attribute_units = ["m/s", "m/s", "rad/s", "m", "rad", "m/s", *["rad"] * n_joints]

    def attributes(self) -> np.ndarray:
        unwrapped = self.env.unwrapped
        hull = unwrapped.hull
        vel = hull.GetLocalVector(hull.linearVelocity)
        joints = [j.angle for j in unwrapped.joints]
        speed = abs(hull.linearVelocity[0])  # the world frame's horizontal speed, as on MuJoCo walkers
        return np.array([vel[0], vel[1], hull.angularVelocity, hull.position[1], hull.angle, speed, *joints], np.float64)
