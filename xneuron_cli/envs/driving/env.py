"""``MetaDriveLikeEnv``: the ``metadrive-like`` env itself (its scene, step, observation, reward and branching
state; module docstring of :mod:`xneuron_cli.envs.driving`)."""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
from gymnasium import spaces
from highway_env import utils
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.graphics import EnvViewer
from highway_env.road.lane import LineType, StraightLane
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.objects import Obstacle, RoadObject

from xneuron_cli.envs.driving.traffic import DORMANT_GAP, _Action, _Dormant, _Ego, _StraightRoad, _Traffic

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
