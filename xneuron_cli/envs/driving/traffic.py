"""The vehicles and the road of ``metadrive-like``: highway-env's IDM/MOBIL traffic with its per-step maths in scalar
``math``, the ego (it keeps driving after a contact), left-positive continuous actions, a straight road with fast
neighbour search and a collision pre-check, and the dormant traffic far ahead of the ego (module docstring of
:mod:`xneuron_cli.envs.driving`)."""

from __future__ import annotations

import bisect
import math
from typing import Any

import numpy as np
from highway_env import utils
from highway_env.envs.common.action import ContinuousAction
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

DORMANT_GAP = 15.0  # [m] front-to-front spacing of queued dormant records


class _Geometry:
    """Mixin: the lane index on the straight road is its rounded lateral position (no 3-lane search)."""

    def on_state_update(self) -> None:
        if self.road:
            self.lane_index = self.road.lane_index_at(self.position)
            self.lane = self.road.network.get_lane(self.lane_index)


class _Traffic(_Geometry, IDMVehicle):
    """highway-env's IDM/MOBIL vehicle, with its per-step maths in scalar ``math`` (numpy on scalars is slow).

    Same model and parameters; the road is straight along x, so lane coordinates are plain differences.
    """

    def act(self, action: dict | str | None = None) -> None:
        if self.crashed:
            return
        if self.enable_lane_change:
            self.change_lane_policy()
        steering = self.steering_control(self.target_lane_index)
        front, rear = self.road.neighbour_vehicles(self, self.lane_index)
        acceleration = self.acceleration(self, front, rear)
        if self.lane_index != self.target_lane_index:
            front, rear = self.road.neighbour_vehicles(self, self.target_lane_index)
            acceleration = min(acceleration, self.acceleration(self, front, rear))
        acceleration = min(max(acceleration, -self.ACC_MAX), self.ACC_MAX)
        self.action = {"steering": steering, "acceleration": acceleration}

    def steering_control(self, target_lane_index: tuple[str, str, int]) -> float:
        lane = self.road.network.get_lane(target_lane_index)
        lateral = self.position[1] - lane.start[1]
        speed = utils.not_zero(self.speed)
        heading_command = math.asin(min(max(-self.KP_LATERAL * lateral / speed, -1.0), 1.0))
        heading_ref = lane.heading + min(max(heading_command, -math.pi / 4), math.pi / 4)
        rate = self.KP_HEADING * _wrap(heading_ref - self.heading)
        slip = math.asin(min(max(self.LENGTH / 2 / speed * rate, -1.0), 1.0))
        steering = math.atan(2 * math.tan(slip))
        return min(max(steering, -self.MAX_STEERING_ANGLE), self.MAX_STEERING_ANGLE)

    def acceleration(self, ego_vehicle: Any, front_vehicle: Any = None, rear_vehicle: Any = None) -> float:
        if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
            return 0.0
        target = getattr(ego_vehicle, "target_speed", 0.0)
        if ego_vehicle.lane and ego_vehicle.lane.speed_limit is not None:
            target = min(max(target, 0.0), ego_vehicle.lane.speed_limit)
        ratio = max(ego_vehicle.speed, 0.0) / abs(utils.not_zero(target))
        acceleration = self.COMFORT_ACC_MAX * (1.0 - ratio**self.DELTA)
        if front_vehicle:
            d = front_vehicle.position[0] - ego_vehicle.position[0]
            gap = self.desired_gap(ego_vehicle, front_vehicle)
            acceleration -= self.COMFORT_ACC_MAX * (gap / utils.not_zero(d)) ** 2
        return acceleration

    def desired_gap(self, ego_vehicle: Any, front_vehicle: Any = None, projected: bool = True) -> float:
        ab = -self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN
        h = ego_vehicle.heading
        ego_speed, front_speed = ego_vehicle.speed, front_vehicle.speed
        dv = ego_speed - front_speed * math.cos(front_vehicle.heading - h) if projected else ego_speed - front_speed
        return self.DISTANCE_WANTED + ego_speed * self.TIME_WANTED + ego_speed * dv / (2 * math.sqrt(ab))

    def lane_distance_to(self, other: RoadObject, lane: Any = None) -> float:
        return np.nan if not other else float(other.position[0] - self.position[0])


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


class _Ego(_Geometry, Vehicle):
    """The controlled vehicle: records which objects it touched and never reverses.

    highway-env sets ``crashed`` on contact, which freezes a vehicle; the env clears it after every
    simulation step so the ego keeps driving, and counts collisions from ``contacts`` instead.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.contacts: set[int] = set()

    def handle_collisions(self, other: RoadObject, dt: float = 0) -> None:
        crashed, impact = self.crashed, self.impact
        self.crashed, self.impact = False, None
        super().handle_collisions(other, dt)
        if self.crashed or self.impact is not None:
            self.contacts.add(other.uid)
            if self.front_distance_to(other) > 0:  # ran into it: keep at most its speed, like an inelastic hit
                along = other.speed * math.cos(other.heading - self.heading)
                self.speed = min(self.speed, max(along, 0.0))
        self.crashed = crashed or self.crashed
        if self.impact is None:
            self.impact = impact

    def step(self, dt: float) -> None:
        super().step(dt)
        self.speed = min(max(self.speed, 0.0), self.MAX_SPEED)

    @property
    def target_speed(self) -> float:
        """What IDM/MOBIL traffic assumes the ego wants (else highway-env takes 0 and thinks it brakes hard)."""
        return self.speed


class _Action(ContinuousAction):
    """highway-env's ContinuousAction with left-positive steering and the ego's vehicle class."""

    @property
    def vehicle_class(self) -> type:
        return _Ego

    def get_action(self, action: np.ndarray) -> dict:
        command = super().get_action(action)
        command["steering"] = -command["steering"]
        return command


class _StraightRoad(Road):
    """A Road of parallel straight lanes along x from x = 0, with fast neighbour search and collision pre-check.

    highway-env scans every object per query and checks every pair per step in Python; here lane occupants
    are indexed once per step (same lane membership rule) and pairs are pre-filtered by swept bounding
    boxes in numpy before highway-env's own collision test.
    """

    def __init__(self, *args: Any, lane_width: float, lanes: int, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.lane_width, self.lanes = lane_width, lanes
        self._occupants: dict[int, tuple[list[float], list]] | None = None

    def lane_index_at(self, position: np.ndarray) -> tuple[str, str, int]:
        lane = min(max(round(position[1] / self.lane_width), 0), self.lanes - 1)
        return ("0", "1", lane)

    def act(self) -> None:
        """Index every lane's occupants by x once; IDM/MOBIL then look neighbours up by bisection."""
        objs = self.vehicles + self.objects
        self._occupants = {}
        for lane_id, lane in enumerate(self.network.graph["0"]["1"]):
            y0, half = lane.start[1], lane.width / 2 + 1  # highway-env's on_lane(margin=1)
            lo, hi = -lane.VEHICLE_LENGTH, lane.length + lane.VEHICLE_LENGTH
            rows = sorted(
                (o.position[0], k)
                for k, o in enumerate(objs)
                if abs(o.position[1] - y0) <= half and lo <= o.position[0] < hi
            )
            self._occupants[lane_id] = ([x for x, _ in rows], [objs[k] for _, k in rows])
        try:
            super().act()
        finally:
            self._occupants = None

    def neighbour_vehicles(self, vehicle: Vehicle, lane_index: Any = None) -> tuple[Any, Any]:
        lane_index = lane_index or vehicle.lane_index
        if self._occupants is None or not lane_index:
            return super().neighbour_vehicles(vehicle, lane_index)
        xs, occupants = self._occupants[lane_index[2]]
        i = bisect.bisect_left(xs, vehicle.position[0])
        front = next((o for o in occupants[i:] if o is not vehicle), None)
        rear = next((o for o in reversed(occupants[:i]) if o is not vehicle), None)
        return front, rear

    def step(self, dt: float) -> None:
        for vehicle in self.vehicles:
            vehicle.step(dt)
        vehicles, objects = self.vehicles, self.objects
        n = len(vehicles)
        if not n:
            return
        close = _maybe_touching(vehicles + objects, n, dt)
        # Row-major order = highway-env's: vehicle i against later vehicles, then against objects.
        for i, j in np.argwhere(close):
            vehicles[i].handle_collisions(vehicles[j] if j < n else objects[j - n], dt)


def _maybe_touching(objs: list, n: int, dt: float) -> np.ndarray:
    """(n, len(objs)) mask of pairs (first n against later ones) whose axis-aligned bounding boxes, one
    swept by the relative motion over dt, overlap (plus 1 cm): the only pairs that can touch."""
    x, y, heading, length, width, speed = np.array(
        [(o.position[0], o.position[1], o.heading, o.LENGTH, o.WIDTH, o.speed) for o in objs]
    ).T
    c, s = np.cos(heading), np.sin(heading)
    ext_x = np.abs(c) * length / 2 + np.abs(s) * width / 2
    ext_y = np.abs(s) * length / 2 + np.abs(c) * width / 2
    vx, vy = speed * c, speed * s
    close = np.ones((n, len(objs)), dtype=bool)
    for p, e, v in ((x, ext_x, vx), (y, ext_y, vy)):
        reach = e[:n, None] + e[None] + np.abs(v[:n, None] - v[None]) * dt + 0.01
        close &= np.abs(p[:n, None] - p[None]) <= reach
    return np.triu(close, k=1)


class _Dormant:
    """Traffic far ahead of the ego, kept as arrays and moved at free-flow speed, queueing per lane.

    Simulating every IDM vehicle on the road costs O(n) Python per vehicle and step; far ahead of the ego
    none of them can matter, so they drive on as records and become IDM vehicles when the ego nears.
    """

    def __init__(self) -> None:
        self.s = np.zeros(0)
        self.lane = np.zeros(0, dtype=int)
        self.speed = np.zeros(0)
        self.delta = np.zeros(0)
        self.uid = np.zeros(0, dtype=int)

    def add(self, s: float, lane: int, speed: float, delta: float, uid: int) -> None:
        self.s, self.lane = np.append(self.s, s), np.append(self.lane, lane)
        self.speed, self.delta = np.append(self.speed, speed), np.append(self.delta, delta)
        self.uid = np.append(self.uid, uid)

    def advance(self, dt: float) -> None:
        """Move each record at its speed, but never closer than DORMANT_GAP to the one ahead in its lane."""
        if not self.s.size or dt <= 0:
            return
        s = self.s + self.speed * dt
        for lane in np.unique(self.lane):
            idx = np.flatnonzero(self.lane == lane)
            idx = idx[np.argsort(-self.s[idx], kind="stable")]  # front first
            k = np.arange(idx.size) * DORMANT_GAP
            s[idx] = np.minimum.accumulate(s[idx] + k) - k
        self.s = s

    def pop_before(self, limit: float) -> list[tuple[float, int, float, float, int]]:
        """Remove and return (nearest first) the records behind ``limit``."""
        mask = self.s < limit
        order = np.flatnonzero(mask)[np.argsort(self.s[mask], kind="stable")]
        out = [
            (float(self.s[i]), int(self.lane[i]), float(self.speed[i]), float(self.delta[i]), int(self.uid[i]))
            for i in order
        ]
        keep = ~mask
        self.s, self.lane, self.speed = self.s[keep], self.lane[keep], self.speed[keep]
        self.delta, self.uid = self.delta[keep], self.uid[keep]
        return out
