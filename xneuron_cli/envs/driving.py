"""The ``metadrive-like`` driving environment: a straight multi-lane road on highway-env.

The ego drives a kinematic bicycle (highway-env ``Vehicle``) with a continuous ``[acceleration, steering]``
action in [-1, 1]^2, mapped linearly (as highway-env's ``ContinuousAction``) to ``acceleration_range`` m/s^2
and ``steering_range`` rad. Unlike highway-env, a positive steering action turns LEFT, like every lateral
quantity here. Other vehicles are highway-env IDM/MOBIL vehicles; obstacles are highway-env ``Obstacle``.

Episode: the ego starts ``start`` m down the road and must reach the destination ``length`` m further on.
It ends (terminated) off road (centre beyond a road edge) or at the destination; truncated after
``max_steps`` policy steps. Collisions do not end it: the ego keeps driving (its speed drops to that of
what it hit, when that is ahead of it). ``cost`` is +1 per collision onset (one per object; a contact with
the same object within ``CONTACT_COOLDOWN`` s of the previous one is the same collision) and +1 off road.

Observation (float32, ``OBS_SIZE`` = 24; left-positive; no absolute x, so a policy generalises along the road)
    0  speed / 30 m/s
    1  heading relative to the lane / (pi/4) rad
    2  lateral offset from the current lane centre / (lane_width/2)
    3  distance from the ego centre to the left road edge / road width
    4  distance to the right road edge / road width
    5  applied steering angle / max steering
    6  applied acceleration / max acceleration
    7  yaw rate over the last step / 1 rad/s (clipped to [-1, 1])
    8  a lane exists to the left (1/0)
    9  a lane exists to the right (1/0)
    10-21  lanes [left, current, right] x [front gap, front rel. speed, rear gap, rear rel. speed]:
           gap = bumper-to-bumper distance / 100 m in [0, 1] (1: nothing within 100 m; 0 for a missing lane),
           rel. speed = (other - ego) longitudinal speed / 30 m/s in [-1, 1] (0 when nothing there);
           an object belongs to the lane its centre is in
    22-23  path sensor: front gap and rel. speed of the nearest object ahead overlapping the ego's width,
           whatever lane its centre is in (catches cut-ins and obstacles on a lane line)

Reward (per step; see ``_reward``)
    speed: 1 inside the target band ``target_speed`` (20-25 m/s), falling linearly to 0 at 0 m/s and at
        band top + 10 m/s; the band is capped by a safe following speed behind the nearest object ahead
        (current lane or path sensor), leader speed + (gap - 10 m) / 1.5 s, so following slower traffic
        earns the full speed reward and overtaking earns nothing; a leader slower than 0.5 m/s (a static
        obstacle) caps nothing, so waiting behind an obstacle earns no speed reward;
    - 0.3 (lateral offset / half lane width)^2 - 0.1 (heading / 0.2 rad)^2: stay centred and straight;
    - 10 per collision onset, - 20 off road, - 5 per lane change, + 20 at the destination
    (``REWARD_WEIGHTS``). Per step it is at most 1, so a 1000 m episode at ~21 m/s returns about 490.

Kinematic attributes (``ATTRIBUTES``): speed, acceleration (speed change over the last step / dt), applied
steering angle, heading relative to the lane, yaw rate (heading change over the last step / dt), lateral
offset from the current lane centre; left-positive (turning left gives a positive yaw rate). highway-env's
y axis points to the right of the driving direction, hence the sign flips.

Branching: ``get_state()`` deep-copies everything that evolves (road, vehicles, obstacles, RNG, counters);
``set_state()`` deep-copies it back, so one snapshot can be restored any number of times, bit-exactly.

Speed
    measured figures and the command that measured them: ``docs/driving-env.md``.
"""

from __future__ import annotations

import bisect
import copy
import math
from typing import Any

import numpy as np
from gymnasium import spaces
from highway_env import utils
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.action import ContinuousAction
from highway_env.envs.common.graphics import EnvViewer
from highway_env.road.lane import LineType, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Obstacle, RoadObject

ATTRIBUTES = (
    ("speed", "m/s"),
    ("acceleration", "m/s^2"),
    ("steering", "rad"),
    ("heading", "rad"),
    ("yaw_rate", "rad/s"),
    ("lateral_offset", "m"),
)
OBS_SIZE = 24
SENSOR_RANGE = 100.0  # [m] gaps are normalised by this and clipped to it
SPEED_SCALE = 30.0  # [m/s]
CONTACT_COOLDOWN = 1.0  # [s] contacts with one object closer together than this are one collision
LANE_CHANGE_MARGIN = 0.5  # [m] past the lane line before a lane change counts (hysteresis)
# Mean gap between consecutive vehicles in one lane [m], per density level 0..6 (0: no traffic).
DENSITY_HEADWAY = (math.inf, 200.0, 120.0, 80.0, 55.0, 40.0, 30.0)
# Traffic is simulated only near the ego [m]: dormant records wake up ACTIVE_AHEAD ahead of it, vehicles
# that get DORMANT_AHEAD ahead go dormant again, those DROP_BEHIND behind are dropped.
ACTIVE_AHEAD, DORMANT_AHEAD, DROP_BEHIND = 200.0, 300.0, 150.0
DORMANT_GAP = 15.0  # [m] front-to-front spacing of queued dormant records
FOLLOW_GAP, FOLLOW_TIME = 10.0, 1.5  # [m], [s]: safe speed behind a leader = its speed + (gap - 10 m) / 1.5 s
STOPPED_SPEED = 0.5  # [m/s]: a leader this slow (a static obstacle) does not cap the speed band
REWARD_WEIGHTS = {
    "offset": 0.3,
    "heading": 0.1,
    "collision": 10.0,
    "off_road": 20.0,
    "lane_change": 5.0,
    "success": 20.0,
}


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


class MetaDriveLikeEnv(AbstractEnv):
    """Straight multi-lane road with IDM traffic, static obstacles and a destination (see module doc)."""

    def __init__(self, render_mode: str | None = None, **config: Any) -> None:
        unknown = set(config) - set(self.default_config())
        if unknown:
            raise TypeError(f"unknown MetaDriveLikeEnv option(s): {sorted(unknown)}")
        self._ep: dict[str, Any] = {}
        super().__init__(config, render_mode=render_mode)

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(
            lanes=3,
            length=1000.0,  # [m] from the ego's start to the destination
            start=100.0,  # [m] ego start along the road (traffic also spawns behind it)
            lane_width=StraightLane.DEFAULT_WIDTH,
            density=0,
            obstacles=0,
            max_steps=800,
            policy_frequency=10,
            simulation_frequency=20,
            speed_limit=30.0,
            target_speed=(20.0, 25.0),
            ego_speed=(10.0, 22.0),  # initial speed range [m/s]
            ego_lane=None,  # None: random
            traffic_speed=(15.0, 25.0),  # IDM target speeds [m/s]
            acceleration_range=(-5.0, 5.0),
            steering_range=(-math.pi / 12, math.pi / 12),
            screen_width=800,
            screen_height=200,
            centering_position=[0.3, 0.5],
            scaling=5.0,
        )
        return config

    # ----------------------------------------------------------------- spaces and scene
    def define_spaces(self) -> None:
        cfg = self.config
        self.observation_type = None
        self.action_type = _Action(
            self,
            acceleration_range=tuple(cfg["acceleration_range"]),
            steering_range=tuple(cfg["steering_range"]),
        )
        self.action_space = self.action_type.space()
        self.observation_space = spaces.Box(-5.0, 5.0, shape=(OBS_SIZE,), dtype=np.float32)

    def _reset(self) -> None:
        cfg = self.config
        if not 0 <= int(cfg["density"]) < len(DENSITY_HEADWAY):
            raise ValueError(f"density must be 0..{len(DENSITY_HEADWAY) - 1}, got {cfg['density']}")
        self.road = self._make_road()
        self._uid = 0
        ego = self._make_ego()
        self.road.vehicles.append(ego)
        self.controlled_vehicles = [ego]
        self._place_obstacles()
        self._place_traffic()
        self._ep = self._fresh_episode(ego)

    def _make_road(self) -> _StraightRoad:
        cfg = self.config
        lanes, width = int(cfg["lanes"]), float(cfg["lane_width"])
        end = cfg["start"] + cfg["length"] + 200.0  # road goes on past the destination
        net = RoadNetwork()
        for lane in range(lanes):
            lines = [
                LineType.CONTINUOUS_LINE if lane == 0 else LineType.STRIPED,
                LineType.CONTINUOUS_LINE if lane == lanes - 1 else LineType.NONE,
            ]
            y = lane * width
            net.add_lane("0", "1", StraightLane([0.0, y], [end, y], width, lines, speed_limit=cfg["speed_limit"]))
        return _StraightRoad(net, np_random=self.np_random, lane_width=width, lanes=lanes)

    def _tag_id(self) -> int:
        """A stable object id (survives deepcopy, unlike ``id()``) for collision bookkeeping."""
        self._uid += 1
        return self._uid - 1

    def _tag(self, obj: RoadObject) -> RoadObject:
        obj.uid = self._tag_id()
        return obj

    def _make_ego(self) -> _Ego:
        cfg, rng = self.config, self.np_random
        lane = cfg["ego_lane"] if cfg["ego_lane"] is not None else int(rng.integers(cfg["lanes"]))
        y = lane * cfg["lane_width"] + rng.uniform(-0.3, 0.3)
        heading, speed = rng.uniform(-0.02, 0.02), rng.uniform(*cfg["ego_speed"])
        return self._tag(_Ego(self.road, [cfg["start"], y], heading, speed))

    def _place_obstacles(self) -> None:
        """Obstacles ahead of the ego, 30 m apart where the road allows, so they rarely block every lane."""
        cfg, rng = self.config, self.np_random
        lo, hi = cfg["start"] + 80.0, cfg["start"] + cfg["length"] - 40.0
        placed: list[float] = []
        for _ in range(int(cfg["obstacles"])):
            for _attempt in range(50):
                s = float(rng.uniform(lo, hi))
                if all(abs(s - p) >= 30.0 for p in placed):
                    break
            placed.append(s)
            lane = int(rng.integers(cfg["lanes"]))
            self.road.objects.append(self._tag(Obstacle(self.road, [s, lane * cfg["lane_width"]])))

    def _place_traffic(self) -> None:
        """IDM vehicles over the whole road at the density's mean gap, clear of the ego and obstacles.

        Only those near the ego are simulated; the rest wait as cheap dormant records (see _Dormant).
        """
        cfg, rng = self.config, self.np_random
        self._dormant = _Dormant()
        headway = DENSITY_HEADWAY[int(cfg["density"])]
        if not math.isfinite(headway):
            return
        ego = self.vehicle
        end = self._road_end() - 60.0
        for lane in range(int(cfg["lanes"])):
            s = float(rng.uniform(0.0, headway))
            while s < end:
                speed = float(rng.uniform(*cfg["traffic_speed"]))
                delta = float(rng.uniform(*IDMVehicle.DELTA_RANGE))
                if self._free_spot(s, lane, ego):
                    self._dormant.add(s, lane, speed, delta, self._tag_id())
                s += headway * float(rng.uniform(0.6, 1.4))
        self._update_traffic(ego, dt=0.0)

    def _free_spot(self, s: float, lane: int, ego: _Ego) -> bool:
        same_lane = lane == ego.lane_index[2]
        ds = s - ego.position[0]
        if (-20.0 if same_lane else -12.0) < ds < (40.0 if same_lane else 12.0):
            return False
        return all(abs(o.position[0] - s) > 15.0 or o.lane_index[2] != lane for o in self.road.objects)

    def _road_end(self) -> float:
        return float(self.road.network.get_lane(("0", "1", 0)).length)

    def _update_traffic(self, ego: _Ego, dt: float) -> None:
        """Keep only the traffic within [-DROP_BEHIND, +DORMANT_AHEAD] m of the ego simulated."""
        x, end = ego.position[0], self._road_end() - 30.0
        kept = []
        for v in self.road.vehicles:
            if v is not ego and v.position[0] > x + DORMANT_AHEAD and not v.crashed:
                self._dormant.add(v.position[0], v.lane_index[2], v.target_speed, v.DELTA, v.uid)
            elif v is ego or x - DROP_BEHIND < v.position[0] < end:
                kept.append(v)
        self.road.vehicles = kept
        self._dormant.advance(dt)
        for s, lane, speed, delta, uid in self._dormant.pop_before(x + ACTIVE_AHEAD):
            self._activate(s, lane, speed, delta, uid)

    def _activate(self, s: float, lane: int, speed: float, delta: float, uid: int) -> None:
        """Turn a dormant record into an IDM vehicle, queued behind whatever occupies its spot."""
        s, speed = self._queue_behind(s, lane, speed)
        car = _Traffic(self.road, [s, lane * self.config["lane_width"]], 0.0, speed, target_speed=speed)
        car.DELTA, car.uid = delta, uid
        self.road.vehicles.append(car)

    def _queue_behind(self, s: float, lane: int, speed: float) -> tuple[float, float]:
        for _ in range(20):
            blocking = [
                o
                for o in self.road.vehicles + self.road.objects
                if o.lane_index[2] == lane and abs(o.position[0] - s) < DORMANT_GAP
            ]
            if not blocking:
                break
            first = min(blocking, key=lambda o: o.position[0])
            s, speed = first.position[0] - DORMANT_GAP, min(speed, max(first.speed, 0.0))
        return s, speed

    def _fresh_episode(self, ego: _Ego) -> dict[str, Any]:
        offset, heading = self._lane_frame(ego)
        return {
            "t": 0,
            "crashes": 0,
            "total_cost": 0.0,
            "lane_changes": 0,
            "lane": ego.lane_index[2],
            "last_contact": {},
            "attributes": np.array([ego.speed, 0.0, 0.0, heading, 0.0, offset], dtype=np.float64),
        }

    # ----------------------------------------------------------------- stepping
    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self.road is None or self.vehicle is None:
            raise RuntimeError("call reset() before step()")
        ego, ep, cfg = self.vehicle, self._ep, self.config
        speed0, heading0, s0 = ego.speed, ego.heading, ego.position[0]
        self.action_type.act(np.asarray(action, dtype=np.float64))
        frames = int(cfg["simulation_frequency"] // cfg["policy_frequency"])
        new_crashes = 0
        for _ in range(frames):
            self.road.act()
            self.road.step(1.0 / cfg["simulation_frequency"])
            self.steps += 1
            new_crashes += self._collect_contacts(ego)
            self._automatic_rendering()
        self.enable_auto_render = False
        self.time += 1.0 / cfg["policy_frequency"]
        ep["t"] += 1
        self._update_traffic(ego, 1.0 / cfg["policy_frequency"])
        self._update_attributes(ego, speed0, heading0)
        lane_changed = self._update_lane(ego)
        off_road = self._off_road(ego)
        success = not off_road and ego.position[0] >= cfg["start"] + cfg["length"]
        cost = float(new_crashes + off_road)
        ep["crashes"] += new_crashes
        ep["total_cost"] += cost
        obs, leader = self._observe(ego)
        reward = self._reward(ego, leader, new_crashes, off_road, success, lane_changed)
        terminated = bool(off_road or success)
        truncated = bool(ep["t"] >= cfg["max_steps"] and not terminated)
        info = self._info_dict(ego, cost, off_road, success, ego.position[0] - s0)
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, truncated, info

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super(AbstractEnv, self).reset(seed=seed, options=options)
        if options and "config" in options:
            self.configure(options["config"])
        self.update_metadata()
        self.define_spaces()
        self.time = self.steps = 0
        self.done = False
        self._reset()
        obs, _ = self._observe(self.vehicle)
        info = self._info_dict(self.vehicle, 0.0, False, False, 0.0)
        if self.render_mode == "human":
            self.render()
        return obs, info

    def _collect_contacts(self, ego: _Ego) -> int:
        """Count contacts with objects not touched in the last CONTACT_COOLDOWN s; let the ego drive on."""
        now = self.steps / self.config["simulation_frequency"]
        last = self._ep["last_contact"]
        onsets = sum(1 for uid in ego.contacts if now - last.get(uid, -math.inf) > CONTACT_COOLDOWN)
        for uid in ego.contacts:
            last[uid] = now
        ego.contacts.clear()
        ego.crashed = False
        return onsets

    def _lane_frame(self, ego: _Ego) -> tuple[float, float]:
        """(lateral offset from the current lane centre, heading relative to the lane), left-positive."""
        _, lateral = ego.lane.local_coordinates(ego.position)
        return -lateral, -utils.wrap_to_pi(ego.heading - ego.lane.heading_at(0.0))

    def _update_attributes(self, ego: _Ego, speed0: float, heading0: float) -> None:
        dt = 1.0 / self.config["policy_frequency"]
        offset, heading = self._lane_frame(ego)
        yaw_rate = -utils.wrap_to_pi(ego.heading - heading0) / dt
        steering = -float(ego.action["steering"])
        self._ep["attributes"] = np.array(
            [ego.speed, (ego.speed - speed0) / dt, steering, heading, yaw_rate, offset], dtype=np.float64
        )

    def _update_lane(self, ego: _Ego) -> bool:
        """Count a lane change once the ego centre is LANE_CHANGE_MARGIN past the line into a new lane."""
        ep, width = self._ep, self.config["lane_width"]
        lane = ego.lane_index[2]
        if lane == ep["lane"] or abs(ego.position[1] - lane * width) > width / 2 - LANE_CHANGE_MARGIN:
            return False
        ep["lane"] = lane
        ep["lane_changes"] += 1
        return True

    def _off_road(self, ego: _Ego) -> bool:
        width, y = self.config["lane_width"], ego.position[1]
        return bool(y < -width / 2 or y > (self.config["lanes"] - 0.5) * width or ego.position[0] < 0.0)

    # ----------------------------------------------------------------- observation, reward, info
    def _observe(self, ego: _Ego) -> tuple[np.ndarray, tuple[float, float]]:
        """The observation vector and the (gap, speed) of the nearest object ahead (for the reward)."""
        cfg = self.config
        width, lanes = float(cfg["lane_width"]), int(cfg["lanes"])
        offset, heading = self._lane_frame(ego)
        lane = ego.lane_index[2]
        y = ego.position[1]
        road_width = lanes * width
        ego_part = [
            ego.speed / SPEED_SCALE,
            heading / (math.pi / 4),
            offset / (width / 2),
            (y + width / 2) / road_width,
            ((lanes - 0.5) * width - y) / road_width,
            self._ep["attributes"][2] / cfg["steering_range"][1],
            float(ego.action["acceleration"]) / cfg["acceleration_range"][1],
            float(np.clip(self._ep["attributes"][4], -1.0, 1.0)),
            float(lane > 0),
            float(lane < lanes - 1),
        ]
        others = [o for o in self.road.vehicles if o is not ego] + self.road.objects
        gap, ahead, rel_v, lane_of, lat = self._relative(ego, others)
        sensors: list[float] = []
        for side in (lane - 1, lane, lane + 1):  # left, current, right (lane 0 is leftmost)
            if not 0 <= side < lanes:
                sensors += [0.0, 0.0, 0.0, 0.0]
                continue
            in_lane = lane_of == side
            sensors += self._nearest(gap, rel_v, in_lane & ahead) + self._nearest(gap, rel_v, in_lane & ~ahead)
        widths = np.array([o.WIDTH for o in others])
        path = self._nearest(gap, rel_v, ahead & (np.abs(lat) < (ego.WIDTH + widths) / 2 + 0.3))
        obs = np.clip(np.array(ego_part + sensors + path, dtype=np.float32), -5.0, 5.0)
        leader = min(path, sensors[4:6])  # the nearer of the path object and the current-lane leader
        lead_speed = ego.speed * math.cos(ego.heading) + leader[1] * SPEED_SCALE
        return obs, (leader[0] * SENSOR_RANGE, lead_speed)

    def _relative(self, ego: _Ego, others: list) -> tuple[np.ndarray, ...]:
        """Bumper-to-bumper gaps, ahead flags, relative longitudinal speeds, lanes, lateral offsets."""
        pos = np.array([o.position for o in others]).reshape(-1, 2)
        length = np.array([o.LENGTH for o in others])
        speed = np.array([o.speed * math.cos(o.heading) for o in others])
        ds = pos[:, 0] - ego.position[0]
        gap = np.maximum(np.abs(ds) - (length + ego.LENGTH) / 2, 0.0)
        lanes = np.clip(np.rint(pos[:, 1] / self.config["lane_width"]), 0, self.config["lanes"] - 1)
        rel_v = speed - ego.speed * math.cos(ego.heading)
        return gap, ds >= 0, rel_v, lanes.astype(int), pos[:, 1] - ego.position[1]

    @staticmethod
    def _nearest(gap: np.ndarray, rel_v: np.ndarray, mask: np.ndarray) -> list[float]:
        """[gap / SENSOR_RANGE, rel. speed / SPEED_SCALE] of the nearest masked object ([1, 0] if none)."""
        idx = np.flatnonzero(mask & (gap < SENSOR_RANGE))
        if not idx.size:
            return [1.0, 0.0]
        k = idx[np.argmin(gap[idx])]
        return [float(gap[k] / SENSOR_RANGE), float(np.clip(rel_v[k] / SPEED_SCALE, -1.0, 1.0))]

    def _reward(
        self, ego: _Ego, leader: tuple[float, float], crashes: int, off_road: bool, success: bool, lane_changed: bool
    ) -> float:
        """Speed in the target band, capped by a safe speed behind the leader; lane centring; event terms.

        Capping the band behind a slower leader makes following it as good as the free road, so the policy
        has nothing to gain from overtaking and keeps its lane.
        """
        lo, hi = self.config["target_speed"]
        gap, lead_speed = leader
        moving = gap < SENSOR_RANGE and lead_speed > STOPPED_SPEED  # waiting behind an obstacle earns nothing
        safe = max(lead_speed + (gap - FOLLOW_GAP) / FOLLOW_TIME, 0.0) if moving else math.inf
        lo, hi = min(lo, safe), min(hi, safe)
        v = ego.speed * math.cos(ego.heading)
        if v < lo:
            speed_score = max(v, 0.0) / lo
        else:
            speed_score = max(1.0 - max(v - hi, 0.0) / 10.0, 0.0)
        offset, heading = self._lane_frame(ego)
        w = REWARD_WEIGHTS
        centring = w["offset"] * (offset / (self.config["lane_width"] / 2)) ** 2 + w["heading"] * (heading / 0.2) ** 2
        events = w["collision"] * crashes + w["off_road"] * off_road + w["lane_change"] * lane_changed
        return float(speed_score - centring - events + w["success"] * success)

    def _info_dict(self, ego: _Ego, cost: float, off_road: bool, success: bool, progress: float) -> dict:
        ep = self._ep
        return {
            "cost": cost,
            "crashes": ep["crashes"],
            "off_road": bool(off_road),
            "success": bool(success),
            "total_cost": ep["total_cost"],
            "lane_changes": ep["lane_changes"],
            "lane": int(ego.lane_index[2]),
            "speed": float(ego.speed),
            "progress": float(progress),
            "distance_to_destination": float(self.config["start"] + self.config["length"] - ego.position[0]),
        }

    def render(self) -> np.ndarray | None:
        if self.render_mode is not None and self.viewer is None:
            self.viewer = EnvViewer(self)
            # highway-env stops drawing under SDL_VIDEODRIVER=dummy; off-screen surfaces draw fine there.
            self.viewer.enabled = self.viewer.enabled or self.viewer.offscreen
        return super().render()

    def place_obstacle(self, ahead: float, lane: int | None = None) -> Obstacle:
        """Put an obstacle ``ahead`` m in front of the ego centre, in ``lane`` (default: the ego's)."""
        ego = self.vehicle
        lane = ego.lane_index[2] if lane is None else int(lane)
        obstacle = self._tag(Obstacle(self.road, [ego.position[0] + ahead, lane * self.config["lane_width"]]))
        self.road.objects.append(obstacle)
        return obstacle

    # ----------------------------------------------------------------- xneuron hooks
    def attributes(self) -> np.ndarray:
        """``ATTRIBUTES`` of the ego after the last step (float64, left-positive)."""
        return self._ep["attributes"].copy()

    def get_state(self) -> dict[str, Any]:
        """Deep copy of everything that evolves, RNG included; restorable any number of times."""
        return copy.deepcopy(self._state_parts())

    def set_state(self, state: dict[str, Any], owned: bool = False) -> None:
        """Restore ``state``; ``owned``: the caller hands it over (a fresh copy nobody else holds), so it is not copied."""
        parts = state if owned else copy.deepcopy(state)
        self.road, self.controlled_vehicles = parts["road"], parts["controlled"]
        self._np_random = parts["rng"]
        self._ep, self._uid, self._dormant = parts["ep"], parts["uid"], parts["dormant"]
        self.time, self.steps = parts["time"], parts["steps"]
        self.action_type.last_action = parts["last_action"]

    def _state_parts(self) -> dict[str, Any]:
        # road.np_random is the env's generator: one deepcopy keeps them the same object.
        return {
            "road": self.road,
            "controlled": self.controlled_vehicles,
            "rng": self._np_random,
            "ep": self._ep,
            "uid": self._uid,
            "dormant": self._dormant,
            "time": self.time,
            "steps": self.steps,
            "last_action": self.action_type.last_action,
        }


def make_env(**kwargs: Any) -> MetaDriveLikeEnv:
    """The ``metadrive-like`` env; kwargs: density, obstacles, lanes, length, max_steps, render_mode, ..."""
    render_mode = kwargs.pop("render_mode", None)
    return MetaDriveLikeEnv(render_mode=render_mode, **kwargs)


def _lane_keeper(env: MetaDriveLikeEnv, obs: np.ndarray, speed: float = 22.0) -> np.ndarray:
    """A proportional lane-keeping controller that follows the current-lane leader (for the benchmark)."""
    v, _, _, heading, _, offset = env.attributes()
    gap, rel = obs[14] * SENSOR_RANGE, obs[15] * SPEED_SCALE
    if gap < SENSOR_RANGE:
        speed = min(speed, max(v + rel + (gap - FOLLOW_GAP) / FOLLOW_TIME, 0.0))
    steer = -(0.5 * offset + 1.5 * heading) / env.config["steering_range"][1]
    throttle = (speed - v) / 2.5 / env.config["acceleration_range"][1]
    return np.clip(np.array([throttle, steer], dtype=np.float32), -1.0, 1.0)


def benchmark(densities: tuple[int, ...] = (0, 1, 6), steps: int = 3000) -> dict[str, dict[str, float]]:
    """Steps/s (lane keeper, resets included) and get_state/set_state times (after 100 steps) per density."""
    import time

    out = {}
    for density in densities:
        env = make_env(density=density)
        obs, _ = env.reset(seed=0)
        episodes, start = 1, time.perf_counter()
        for _ in range(steps):
            obs, _, terminated, truncated, _ = env.step(_lane_keeper(env, obs))
            if terminated or truncated:
                obs, _ = env.reset(seed=episodes)
                episodes += 1
        rate = steps / (time.perf_counter() - start)
        obs, _ = env.reset(seed=0)
        for _ in range(100):
            obs, *_ = env.step(_lane_keeper(env, obs))
        t0 = time.perf_counter()
        for _ in range(50):
            state = env.get_state()
        t1 = time.perf_counter()
        for _ in range(50):
            env.set_state(state)
        t2 = time.perf_counter()
        out[f"density_{density}"] = {
            "steps_per_s": round(rate, 1),
            "vehicles_simulated": len(env.road.vehicles),
            "get_state_ms": round((t1 - t0) / 50 * 1e3, 3),
            "set_state_ms": round((t2 - t1) / 50 * 1e3, 3),
        }
    return out


if __name__ == "__main__":
    import json
    import os

    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    print(json.dumps(benchmark(), indent=2))
