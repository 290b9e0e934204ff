"""The ``metadrive-like`` env (see :mod:`xneuron_cli.envs.driving`) as an xneuron :class:`Env`."""

from __future__ import annotations

from typing import Any

import numpy as np

from xneuron_cli.envs.base import Env


class DrivingEnv(Env):
    def __init__(self, gym_env: Any, name: str) -> None:
        from xneuron_cli.envs.driving import ATTRIBUTES

        super().__init__(gym_env, name)
        self.attribute_names = [n for n, _ in ATTRIBUTES]
        self.attribute_units = [u for _, u in ATTRIBUTES]

    def attributes(self) -> np.ndarray:
        return np.asarray(self.env.attributes(), np.float64)

    def failed(self, info: dict) -> bool:
        """A collision or leaving the road; reaching the destination also ends an episode but is no failure."""
        return bool(info.get("cost", 0.0) > 0 or info.get("off_road", False))

    def snapshot(self) -> Any:
        return self.env.get_state()

    def restore(self, state: Any) -> None:
        self.env.set_state(state)
