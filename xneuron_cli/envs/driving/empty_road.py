"""Lockstep branches of ``metadrive-like`` on a road with nothing on it but the ego, stepped as arrays.

The locating suites (``intervene``, the edit search and its held-out judging) drive on the empty road: density
0, no obstacles. There a branch's step is the ego's action mapping, its kinematic bicycle over the simulation
frames, its lane frame and its observation, and :class:`EmptyRoadBranches` does exactly these float operations,
in the order :meth:`MetaDriveLikeEnv.step <xneuron_cli.envs.driving.env.MetaDriveLikeEnv.step>` and highway-env's
``Vehicle.step`` do them, for every branch at once in numpy. Each row is bit for bit what that step gives for
the branch alone (``tests/test_driving_env.py``); highway-env's own ``lmap`` and ``wrap_to_pi`` take the arrays, and numpy's ``tan``/``arctan``/``cos``/``sin`` give a scalar the
same bits as an array element. A road with traffic or obstacles keeps the per-branch copies of the adapter.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from highway_env.utils import lmap, wrap_to_pi

from xneuron_cli.envs.driving.env import OBS_SIZE, SPEED_SCALE


def ego_only(state: dict[str, Any]) -> bool:
    """Whether ``state`` (``MetaDriveLikeEnv.get_state()``) has the ego alone on the road, free of any contact."""
    road, (ego,) = state["road"], state["controlled"]
    return (
        len(road.vehicles) == 1
        and road.vehicles[0] is ego
        and not road.objects
        and not state["dormant"].s.size
        and not ego.crashed
        and ego.impact is None
        and not ego.contacts
    )


class EmptyRoadBranches:
    """Branches ``0..B-1``, one per restored state, as arrays over branches (module docstring)."""

    def __init__(self, config: dict[str, Any], states: list[dict[str, Any]]) -> None:
        egos = [state["controlled"][0] for state in states]
        self.x = np.array([ego.position[0] for ego in egos], np.float64)
        self.y = np.array([ego.position[1] for ego in egos], np.float64)
        self.heading = np.array([ego.heading for ego in egos], np.float64)
        self.speed = np.array([ego.speed for ego in egos], np.float64)
        self.t = np.array([state["ep"]["t"] for state in states])
        ego = egos[0]
        self.min_speed, self.max_speed, self.half_length = ego.MIN_SPEED, ego.MAX_SPEED, ego.LENGTH / 2
        self.cfg = config

    def step(self, rows: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``DrivingEnv.step_many`` for these branches: observations, done, attributes, failed."""
        cfg = self.cfg
        action = np.asarray(actions, np.float64)
        if not np.all(np.isfinite(action)):
            raise ValueError(f"Invalid action {action!r}: continuous actions must only contain finite values (got NaN or infinity).")
        action = np.clip(action, -1, 1)
        acc, steering = lmap(action[:, 0], [-1, 1], cfg["acceleration_range"]), -lmap(action[:, 1], [-1, 1], cfg["steering_range"])
        x, y, heading, speed = self.x[rows], self.y[rows], self.heading[rows], self.speed[rows]
        speed0, heading0 = speed, heading
        dt = 1.0 / cfg["simulation_frequency"]
        for _ in range(int(cfg["simulation_frequency"] // cfg["policy_frequency"])):
            # highway-env's Vehicle.clip_actions (it keeps the clipped acceleration for the next frames), .step
            acc = np.where(speed > self.max_speed, np.minimum(acc, self.max_speed - speed), acc)
            acc = np.where((speed <= self.max_speed) & (speed < self.min_speed), np.maximum(acc, self.min_speed - speed), acc)
            beta = np.arctan(1 / 2 * np.tan(steering))
            x = x + speed * np.cos(heading + beta) * dt
            y = y + speed * np.sin(heading + beta) * dt
            heading = heading + speed * np.sin(beta) / self.half_length * dt
            speed = speed + acc * dt
            speed = np.minimum(np.maximum(speed, 0.0), self.max_speed)  # the ego never reverses
        self.x[rows], self.y[rows], self.heading[rows], self.speed[rows] = x, y, heading, speed
        self.t[rows] += 1
        width, lanes = float(cfg["lane_width"]), int(cfg["lanes"])
        lane = np.clip(np.rint(y / width), 0, lanes - 1).astype(int)

        policy_dt = 1.0 / cfg["policy_frequency"]
        offset, lane_heading = -(y - lane * width), -wrap_to_pi(heading - 0.0)  # the lane's heading is 0
        yaw_rate = -wrap_to_pi(heading - heading0) / policy_dt
        attributes = np.stack([speed, (speed - speed0) / policy_dt, -steering, lane_heading, yaw_rate, offset], axis=1)

        off_road = (y < -width / 2) | (y > (lanes - 0.5) * width) | (x < 0.0)
        success = ~off_road & (x >= cfg["start"] + cfg["length"])
        terminated = off_road | success
        done = terminated | ((self.t[rows] >= cfg["max_steps"]) & ~terminated)
        return self._observe(y, lane, lane_heading, offset, speed, attributes, acc), done, attributes, off_road

    def _observe(self, y: np.ndarray, lane: np.ndarray, lane_heading: np.ndarray, offset: np.ndarray, speed: np.ndarray,
                 attributes: np.ndarray, acc: np.ndarray) -> np.ndarray:  # fmt: skip
        """``MetaDriveLikeEnv._observe`` with nothing to sense: every existing lane's gaps read "nothing within range"."""
        cfg = self.cfg
        width, lanes = float(cfg["lane_width"]), int(cfg["lanes"])
        road_width = lanes * width
        obs = np.zeros((len(y), OBS_SIZE))
        obs[:, 0] = speed / SPEED_SCALE
        obs[:, 1] = lane_heading / (np.pi / 4)
        obs[:, 2] = offset / (width / 2)
        obs[:, 3] = (y + width / 2) / road_width
        obs[:, 4] = ((lanes - 0.5) * width - y) / road_width
        obs[:, 5] = attributes[:, 2] / cfg["steering_range"][1]
        obs[:, 6] = acc / cfg["acceleration_range"][1]
        obs[:, 7] = np.clip(attributes[:, 4], -1.0, 1.0)
        obs[:, 8], obs[:, 9] = lane > 0, lane < lanes - 1
        obs[:, 10], obs[:, 12] = obs[:, 8], obs[:, 8]  # left lane: front and rear gap 1 (nothing), 0 if no lane
        obs[:, 14], obs[:, 16] = 1.0, 1.0  # current lane
        obs[:, 18], obs[:, 20] = obs[:, 9], obs[:, 9]  # right lane
        obs[:, 22] = 1.0  # path sensor
        return np.clip(obs.astype(np.float32), -5.0, 5.0)

