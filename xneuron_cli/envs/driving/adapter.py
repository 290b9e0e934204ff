"""The ``metadrive-like`` env (:mod:`xneuron_cli.envs.driving`) as an xneuron :class:`Env`.

Lockstep branches on the empty road (every restored state has the ego alone on it, as in the locating suites)
are stepped as arrays over branches (:mod:`~xneuron_cli.envs.driving.empty_road`). Elsewhere they are deep copies of the env, made once per process and reused, each restored from the
snapshot (one unpickled copy of it each) and stepped in turn in this process: the simulator is pure Python, so
threads would not run it in parallel, and ``intervene --workers`` already spreads moments over processes.
What lockstep saves here is the policy: one batched forward per step instead of one per branch.
"""

from __future__ import annotations

import copy
import pickle
from dataclasses import dataclass
from typing import Any

import numpy as np

from xneuron_cli.envs.base import Env


@dataclass(frozen=True)
class RoadUser:
    """A vehicle or obstacle as a scripted driver sees it: centre (x along the road, y to the right; m), size (m),
    speed (m/s) and heading (rad from the road's direction)."""

    x: float
    y: float
    length: float
    width: float
    speed: float
    heading: float


@dataclass(frozen=True)
class Road:
    """The road after the last step: the ego, the lane it is in (0 is the leftmost), everyone else, the lanes."""

    ego: RoadUser
    lane: int
    others: tuple[RoadUser, ...]
    lanes: int
    lane_width: float

    def lane_of(self, user: RoadUser) -> int:
        """The lane a road user's centre is in."""
        return int(min(max(round(user.y / self.lane_width), 0), self.lanes - 1))


def _user(obj: Any) -> RoadUser:
    return RoadUser(float(obj.position[0]), float(obj.position[1]), float(obj.LENGTH), float(obj.WIDTH), float(obj.speed), float(obj.heading))


class DrivingEnv(Env):
    lockstep = True

    def __init__(self, gym_env: Any, name: str) -> None:
        from xneuron_cli.envs.driving.env import ATTRIBUTES

        super().__init__(gym_env, name)
        self.attribute_names = [n for n, _ in ATTRIBUTES]
        self.attribute_units = [u for _, u in ATTRIBUTES]
        self._copies: list[Any] = []
        self._empty_road: Any = None  # EmptyRoadBranches while the restored branches are on the empty road

    def attributes(self) -> np.ndarray:
        return np.asarray(self.env.attributes(), np.float64)

    def road(self) -> Road:
        """The road as the control experiments' scripted driver reads it (the simulator's objects stay inside)."""
        env = self.env
        ego = env.vehicle
        others = [v for v in env.road.vehicles if v is not ego] + list(env.road.objects)
        return Road(_user(ego), int(ego.lane_index[2]), tuple(map(_user, others)), int(env.config["lanes"]), float(env.config["lane_width"]))

    def failed(self, info: dict) -> bool:
        """A collision or leaving the road; reaching the destination also ends an episode but is no failure."""
        return bool(info.get("cost", 0.0) > 0 or info.get("off_road", False))

    def snapshot(self) -> Any:
        return self.env.get_state()

    def restore(self, state: Any) -> None:
        self.env.set_state(state)

    def restore_many(self, states: list[Any]) -> None:
        from xneuron_cli.envs.driving.empty_road import EmptyRoadBranches, ego_only

        self._empty_road = None
        if all(ego_only(state) for state in states):
            self._empty_road = EmptyRoadBranches(self.env.config, states)
            return
        while len(self._copies) < len(states):
            self._copies.append(copy.deepcopy(self.env))
        frozen: dict[int, bytes] = {}  # each distinct state pickled once; unpickling is a faster deep copy than deepcopy
        for env, state in zip(self._copies, states):
            if id(state) not in frozen:
                frozen[id(state)] = pickle.dumps(state, pickle.HIGHEST_PROTOCOL)
            env.set_state(pickle.loads(frozen[id(state)]), owned=True)

    def step_many(self, rows: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        if self._empty_road is not None:
            return self._empty_road.step(np.asarray(rows), actions)
        obs = np.empty((len(rows), self.observation_size), np.float32)
        done, failed = np.zeros(len(rows), bool), np.zeros(len(rows), bool)
        attributes = np.empty((len(rows), len(self.attribute_names)))
        for i, row in enumerate(rows):
            env = self._copies[row]
            o, _, terminated, truncated, info = env.step(actions[i])
            obs[i], done[i], attributes[i] = np.asarray(o, np.float32).ravel(), terminated or truncated, env.attributes()
            failed[i] = self.failed(info)
        return obs, done, attributes, failed
