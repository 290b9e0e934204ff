"""Shared control experiments: a scripted commander stands in for the human and steers through neuron edits.

The paper compares the original policy, Policy Dissection and X-neuron when a human gives behavioural
commands (Fig. 3: driving across seven traffic densities with obstacles; Table I: a walk-forward
quadruped through a course with turns). Here a deterministic commander plays the human, so the same
inputs give the same rows and every method meets the same situations. A method is a
:class:`~xneuron_cli.control.CommandsFile` (its edits add or set activations) or ``None``: the original
policy, which gets no commands at all (0 commands issued).

Driving commander (``metadrive-like``; it reads the env's road, lanes and objects directly). Each step,
in this order:

1. A lane change in progress goes on: it keeps commanding ``turn_left``/``turn_right`` until the ego's
   centre is in the target lane (the bundled policy keeps whatever lane it is in, so a short edit only
   drifts ~1.2 m and is steered back). It is given up after ``max_change_steps``, or when the target
   lane stops being safe (a vehicle within ``gap_ahead``/``gap_behind``); then no new change starts for
   ``cooldown`` steps.
2. The ego is *blocked* when the nearest object ahead with its centre in the ego's lane is a static
   obstacle or a vehicle slower than ``slow_speed``, within ``trigger_gap + trigger_time`` x closing
   speed (at least ``follow_gap``: a slow leader the ego already follows). An object of the lane just
   left that still overlaps the ego's path does not block (that would start a second change). An
   adjacent lane is *free* when it exists, nothing is ahead in it within ``gap_ahead`` (nor nearer than
   the current blocker plus ``better_by``), and nothing behind within ``gap_behind`` plus ``rear_time``
   x how much faster that vehicle is. Blocked, a free lane, and moving (at least ``min_change_speed``:
   steering moves a stopped car nowhere): start a change to it, left before right.
3. No free lane and closing on the object ahead (in the lane or overlapping the ego's width) so fast
   that stopping behind it needs more than ``brake_decel`` (closing^2 / 2(gap - ``stop_margin``)):
   ``decelerate``.
4. Nothing within ``clear_ahead`` in the lane and speed below ``low_speed``: ``accelerate``, kept on
   until the speed is ``speed_margin`` above ``low_speed`` or the lane ahead is no longer clear.

A command the method lacks is never given. "Commands issued" counts command onsets (a step whose
command differs from the previous step's and is not none), the paper's human involvement; a closed-loop
lane change held over many steps is one command.

Course (Table I; a MuJoCo walker with a free root joint, e.g. ``ant-bodyframe``): checkpoints (x, y) are
taken in order, each reached when the torso is within ``radius`` of it (:func:`passed_checkpoints`). The
commander compares the bearing to the next checkpoint with the walker's direction of travel (over the last
second, :func:`travel_heading`). A method whose turn commands are sustained is steered by
:class:`GradedCommander`: no command within 0.15 rad, the gentle turn (``turn_left``/``turn_right``) up
to 0.6 rad, the sharp one (``turn_left_sharp``/``turn_right_sharp``) beyond, each held while the error
asks for it, as the paper's human chose among X-neurons of different yaw rates. Pulsed commands are
steered by :class:`CourseCommander` (a pulse of the command's hold, then ``rest`` steps). Policy
Dissection's tracking mode is :class:`HeadingPID`: a PID on the heading error overwrites its turning
neuron every step (metadriverse/policydissect's tracking experiment).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from xneuron_cli.control import DEFAULT_HOLD, CommandedAgent, CommandsFile, assign_keys, check_fits, message
from xneuron_cli.envs import Env, make_env
from xneuron_cli.errors import XNeuronError
from xneuron_cli.policies import Policy, load_policy
from xneuron_cli.rollout import episode_seed
from xneuron_cli.store import Store

DRIVE_ENV = "metadrive-like"
COURSE_ENV = "gym:Ant-v5"
DRIVE_COMMANDS = ("turn_left", "turn_right", "accelerate", "decelerate")
#: Course command roles, each with the names a commands file may give it (``xneuron commands --from-edits``
#: names a command after its edit): a gentle and a sharp turn to each side, and stop.
COURSE_ALIASES = {
    "turn_left": ("turn_left", "locomotion_turn_left", "turn_left_slow"),
    "turn_right": ("turn_right", "locomotion_turn_right", "turn_right_slow"),
    "turn_left_sharp": ("turn_left_sharp", "turn_left_fast"),
    "turn_right_sharp": ("turn_right_sharp", "turn_right_fast"),
    "stop": ("stop",),
}
#: The default checkpoint course (m), sized from measurement of ant-forward: see :func:`course`.
DEFAULT_CHECKPOINTS = ((8.0, 0.0), (14.0, -8.0), (22.0, -8.0))
DEFAULT_RADIUS = 1.5
#: Policy Dissection's commands: command -> (the attribute whose matched neuron it sets, the wanted direction).
DISSECTION_DRIVE = {
    "turn_left": ("yaw_rate", 1),
    "turn_right": ("yaw_rate", -1),
    "accelerate": ("acceleration", 1),
    "decelerate": ("acceleration", -1),
}


def dissection_commands(
    store: Store, wanted: Mapping[str, tuple[str, int]] = DISSECTION_DRIVE, stds: float = 3.0, hold: int = DEFAULT_HOLD
) -> CommandsFile:
    """Policy Dissection's commands from ``store/dissect``: each sets its attribute's matched neuron.

    The value is the neuron's rollout mean + direction x sign x ``stds`` x its std (sign: the match's
    phase sign), a stand-in for the searched value the baseline tunes by trial and error.
    """
    if not store.has("dissect"):
        raise XNeuronError(f"{store.path} has no dissect step; run `xneuron dissect --store {store.path}` first")
    from xneuron_cli.dissect import matches

    matched = {m["attribute"]: m for m in matches(store)["matches"]}
    rollout = store.group("rollout")
    acts = rollout["activations"][:].reshape(-1, len(rollout.attrs["neuron_names"]))
    acts = acts[~np.isnan(acts).any(axis=1)]
    keys = assign_keys(list(wanted), {})
    commands = {}
    for name, (attribute, direction) in wanted.items():
        if attribute not in matched:
            raise XNeuronError(f"command {name}: {store.path} has no attribute {attribute!r}; it has {', '.join(matched)}")
        m = matched[attribute]
        value = float(acts[:, m["index"]].mean() + direction * m["sign"] * stds * acts[:, m["index"]].std())
        commands[name] = {
            "key": keys[name], "hold": hold, "edits": [{"neuron": m["neuron"], "value": value, "mode": "set"}],
            "description": f"Policy Dissection: {attribute} neuron {m['neuron']} = mean {'+' if direction * m['sign'] > 0 else '-'} {stds:g} std",
        }  # fmt: skip
    config = rollout.attrs["config"]
    try:
        return CommandsFile(env=config["env"], policy_fingerprint=config["policy_fingerprint"], commands=commands)
    except ValidationError as exc:
        raise XNeuronError(message(exc)) from None


# --------------------------------------------------------------------------------------------- driving
@dataclass(frozen=True)
class DriveRules:
    """The driving commander's thresholds (m, s, m/s, m/s^2); the module docstring says how each is used."""

    slow_speed: float = 18.0
    trigger_gap: float = 15.0
    trigger_time: float = 2.5
    follow_gap: float = 40.0
    gap_ahead: float = 25.0
    gap_behind: float = 12.0
    rear_time: float = 1.5
    better_by: float = 10.0
    max_change_steps: int = 40
    min_change_speed: float = 1.0
    cooldown: int = 20
    brake_decel: float = 2.0
    stop_margin: float = 5.0
    clear_ahead: float = 80.0
    low_speed: float = 18.0
    speed_margin: float = 2.0


@dataclass(frozen=True)
class Neighbour:
    """The nearest object ahead or behind in a lane: bumper-to-bumper gap, speed along the road, static."""

    gap: float
    speed: float
    static: bool


def _others(env: Any) -> list:
    return [v for v in env.road.vehicles if v is not env.vehicle] + list(env.road.objects)


def lane_of(env: Any, obj: Any) -> int:
    """The lane an object's centre is in (lane 0 is the leftmost; highway-env's y points right)."""
    return int(np.clip(round(obj.position[1] / env.config["lane_width"]), 0, env.config["lanes"] - 1))


def neighbours(env: Any, lane: int, path: bool = False) -> tuple[Neighbour | None, Neighbour | None]:
    """Nearest (front, rear) in ``lane``; ``path`` also counts objects ahead whose width overlaps the ego's."""
    ego = env.vehicle
    front: Neighbour | None = None
    rear: Neighbour | None = None
    for o in _others(env):
        ds = o.position[0] - ego.position[0]
        overlaps = path and ds >= 0 and abs(o.position[1] - ego.position[1]) < (o.WIDTH + ego.WIDTH) / 2
        if lane_of(env, o) != lane and not overlaps:
            continue
        n = Neighbour(max(abs(ds) - (o.LENGTH + ego.LENGTH) / 2, 0.0), o.speed * math.cos(o.heading), o.speed < 0.5)
        if ds >= 0 and (front is None or n.gap < front.gap):
            front = n
        elif ds < 0 and (rear is None or n.gap < rear.gap):
            rear = n
    return front, rear


@dataclass
class DrivingCommander:
    """The scripted driver (module docstring): ``__call__(env)`` gives this step's command or None."""

    names: Iterable[str] = DRIVE_COMMANDS
    rules: DriveRules = field(default_factory=DriveRules)

    def __post_init__(self) -> None:
        self.names = frozenset(self.names)
        self.reset()

    def reset(self) -> None:
        self.target: int | None = None
        self.change_steps = 0
        self.cooldown = 0
        self.accelerating = False

    def __call__(self, env: Any) -> str | None:
        """``env``: the raw ``MetaDriveLikeEnv`` (``Env.env``) after the last step."""
        self.cooldown = max(self.cooldown - 1, 0)
        lane, speed = env.vehicle.lane_index[2], float(env.vehicle.speed)
        if self.target is not None:
            command = self._continue_change(env, lane, speed)
            if command:
                return command
        front, _ = neighbours(env, lane)
        free = [side for side in (-1, 1) if self._free(env, lane + side, speed, front)]
        turns = [s for s in free if _turn(s) in self.names]
        if turns and not self.cooldown and speed >= self.rules.min_change_speed and self._blocked(front, speed):
            self.target, self.change_steps = lane + turns[0], 1
            return _turn(turns[0])
        path, _ = neighbours(env, lane, path=True)
        if not turns and "decelerate" in self.names and self._too_close(path, speed):
            return "decelerate"
        return "accelerate" if self._speed_up(path, speed) else None

    def _speed_up(self, front: Neighbour | None, speed: float) -> bool:
        r = self.rules
        clear = front is None or front.gap > r.clear_ahead
        limit = r.low_speed + (r.speed_margin if self.accelerating else 0.0)
        self.accelerating = "accelerate" in self.names and clear and speed < limit
        return self.accelerating

    def _continue_change(self, env: Any, lane: int, speed: float) -> str | None:
        target = self.target
        assert target is not None
        if lane == target:
            self.target = None
            return None
        if self.change_steps >= self.rules.max_change_steps or not self._safe(env, target, speed):
            self.target, self.cooldown = None, self.rules.cooldown
            return None
        self.change_steps += 1
        return _turn(target - lane)

    def _blocked(self, front: Neighbour | None, speed: float) -> bool:
        r = self.rules
        if front is None or not (front.static or front.speed < r.slow_speed):
            return False
        return front.gap < max(r.trigger_gap + r.trigger_time * max(speed - front.speed, 0.0), r.follow_gap)

    def _safe(self, env: Any, lane: int, speed: float) -> bool:
        """Nothing in ``lane`` within the safe gap ahead, nor behind (more if it is faster than the ego)."""
        if not 0 <= lane < env.config["lanes"]:
            return False
        r = self.rules
        front, rear = neighbours(env, lane)
        if front is not None and front.gap < r.gap_ahead:
            return False
        return rear is None or rear.gap >= r.gap_behind + r.rear_time * max(rear.speed - speed, 0.0)

    def _free(self, env: Any, lane: int, speed: float, current: Neighbour | None) -> bool:
        """Safe, and better than the current lane: its leader is farther than the current one by ``better_by``."""
        if not self._safe(env, lane, speed):
            return False
        front, _ = neighbours(env, lane)
        return front is None or current is None or front.gap >= current.gap + self.rules.better_by

    def _too_close(self, front: Neighbour | None, speed: float) -> bool:
        if front is None:
            return False
        closing = speed - front.speed
        room = max(front.gap - self.rules.stop_margin, 0.1)
        return closing > 0 and closing**2 / (2 * room) > self.rules.brake_decel


def _turn(side: int) -> str:
    return "turn_left" if side < 0 else "turn_right"


def _policy(policy: Policy | str, env: Env) -> Policy:
    """The policy (loaded for ``env``'s bounds if a spec), refusing one whose input does not fit the env."""
    if isinstance(policy, str):
        policy = load_policy(policy, env.action_low, env.action_high)
    if policy.obs_size != env.observation_size:
        raise XNeuronError(f"policy {policy.source} expects {policy.obs_size} observations but {env.name} gives {env.observation_size}")
    return policy


def _agents(policy: Policy, methods: Mapping[str, CommandsFile | None], env_spec: str) -> dict[str, CommandedAgent | None]:
    if not methods:
        raise XNeuronError("name at least one method, e.g. {'original': None, 'X-neuron': commands}")
    agents: dict[str, CommandedAgent | None] = {}
    for name, commands in methods.items():
        if commands is not None and not isinstance(commands, CommandsFile):
            raise XNeuronError(f"method {name!r}: give a CommandsFile (control.load_commands) or None, not {type(commands).__name__}")
        if commands is not None:
            check_fits(commands, f"method {name!r}", env_spec, policy)
        agents[name] = None if commands is None else CommandedAgent(policy, commands)
    return agents


def _step(agent: CommandedAgent | None, policy: Policy, obs: np.ndarray, command: str | None) -> np.ndarray:
    """The action: the plain policy's (no agent), else the agent's with ``command`` on for this one step."""
    if agent is None:
        return policy.act(obs)[0]
    if command:
        agent.trigger(command, steps=1)
    else:
        agent.cancel()
    return agent.act(obs)


@dataclass
class _Count:
    """Command onsets (the paper's human involvement) and steps with a command on."""

    last: str | None = None
    onsets: int = 0
    steps: int = 0

    def add(self, command: str | None) -> None:
        self.onsets += bool(command) and command != self.last
        self.steps += bool(command)
        self.last = command


def drive_episode(env: Env, policy: Policy, agent: CommandedAgent | None, seed: int, rules: DriveRules | None = None) -> dict:
    """One episode to the env's own end (destination, off road, its ``max_steps``); the commander acts if ``agent``."""
    commander = DrivingCommander(agent.names if agent else (), rules or DriveRules())
    obs, count, reward, steps = env.reset(seed), _Count(), 0.0, 0
    while True:
        command = commander(env.env) if agent else None
        count.add(command)
        obs, r, done, info = env.step(_step(agent, policy, obs, command))
        reward, steps = reward + r, steps + 1
        if done:
            break
    return {
        "seed": seed, "success": bool(info["success"]), "total_cost": float(info["total_cost"]),
        "crashes": int(info["crashes"]), "off_road": bool(info["off_road"]), "steps": steps,
        "time_s": steps / env.env.config["policy_frequency"], "reward": reward,
        "commands": count.onsets, "command_steps": count.steps, "lane_changes": int(info["lane_changes"]),
    }  # fmt: skip


def drive(
    policy: Policy | str,
    methods: Mapping[str, CommandsFile | None],
    densities: Iterable[int] = range(7),
    obstacles: int = 3,
    episodes: int = 3,
    seed: int = 0,
    max_steps: int = 800,
    rules: DriveRules | None = None,
) -> list[dict]:
    """Fig. 3: one row per (density, method), every method on the same episode seeds (``episode_seed``).

    Row: ``success_rate``, mean ``total_cost`` (collisions + off road), ``time_s`` the mean time to the
    destination over the successful episodes only (None if none succeeded), mean ``reward``, mean
    ``commands`` issued (onsets) and ``command_steps``, and each episode's figures in ``per_episode``.
    """
    from xneuron_cli.envs.driving import DENSITY_HEADWAY  # highway-env: only when driving

    densities = list(densities)
    if episodes < 1 or max_steps < 1 or obstacles < 0:
        raise XNeuronError(f"episodes and max_steps must be at least 1 and obstacles not negative, got {episodes}, {max_steps}, {obstacles}")
    if not densities or any(d not in range(len(DENSITY_HEADWAY)) for d in densities):
        raise XNeuronError(f"densities must be traffic levels 0..{len(DENSITY_HEADWAY) - 1}, got {densities}")
    rows = []
    for density in densities:
        env = make_env(DRIVE_ENV, {"density": int(density), "obstacles": int(obstacles), "max_steps": int(max_steps)})
        try:
            pol = _policy(policy, env)
            for method, agent in _agents(pol, methods, DRIVE_ENV).items():
                runs = [drive_episode(env, pol, agent, episode_seed(seed, e), rules) for e in range(episodes)]
                rows.append({"density": int(density), "method": method, **_drive_means(runs)})
        finally:
            env.close()
    return rows


def _drive_means(runs: list[dict]) -> dict:
    times = [r["time_s"] for r in runs if r["success"]]
    mean = lambda k: float(np.mean([r[k] for r in runs]))
    return {
        "episodes": len(runs), "successes": len(times), "success_rate": len(times) / len(runs),
        "total_cost": mean("total_cost"), "time_s": float(np.mean(times)) if times else None,
        "reward": mean("reward"), "commands": mean("commands"), "command_steps": mean("command_steps"),
        "per_episode": runs,
    }  # fmt: skip


# --------------------------------------------------------------------------------------------- course
def heading(env: Env) -> float:
    """Yaw of the root body (rad, counter-clockwise from +x) from its free joint's quaternion (w, x, y, z)."""
    w, x, y, z = env.env.data.qpos[3:7]
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def position(env: Env) -> np.ndarray:
    return np.array(env.env.data.qpos[:2], np.float64)


#: Steps over which the direction of travel is taken (1 s of Ant-v5), and the least distance (m) the
#: walker must have covered in them for it to count (before that, the torso's yaw stands in).
TRAVEL_WINDOW, TRAVEL_MIN = 20, 0.2


def travel_heading(path: Sequence[np.ndarray], env: Env) -> float:
    """Direction of travel (rad, counter-clockwise from +x) over the last ``TRAVEL_WINDOW`` steps of ``path``.

    Not the torso's yaw: ant-forward walks with its torso turned ~0.5 rad right of where it goes, swinging
    by 0.3-0.7 rad (std) about that (measured over 4 straight walks, seeds 1-4), so a commander steering by
    the yaw would turn left all the way down a straight line.
    """
    if len(path) > TRAVEL_WINDOW:
        dx, dy = np.asarray(path[-1]) - np.asarray(path[-1 - TRAVEL_WINDOW])
        if math.hypot(dx, dy) > TRAVEL_MIN:
            return math.atan2(dy, dx)
    return heading(env)


@dataclass
class CourseCommander:
    """Turn toward the next checkpoint when its bearing is off the heading by more than ``threshold`` rad.

    A turn is one command for its hold (the window its edit was tuned for), then ``rest`` steps without
    one before the next decision: held on and on, an edit drives the walker's network far from anything
    it was tuned in, and ant-forward then stumbles instead of turning (measured).
    """

    names: dict[str, str]  # turn_left/turn_right -> the command's name in the method's file
    threshold: float = 0.3
    rest: int = 10
    wait: int = 0

    def want(self, xy: np.ndarray, yaw: float, target: Sequence[float]) -> str | None:
        """The command the bearing to ``target`` asks for (None: on course)."""
        bearing = math.atan2(target[1] - xy[1], target[0] - xy[0])
        off = (bearing - yaw + math.pi) % (2 * math.pi) - math.pi
        want = "turn_left" if off > self.threshold else "turn_right" if off < -self.threshold else None
        return self.names.get(want) if want else None

    def step(self, agent: CommandedAgent, xy: np.ndarray, yaw: float, target: Sequence[float]) -> None:
        """Trigger a turn on ``agent`` if none is on, the rest after the last one is over and one is wanted."""
        self.wait = max(self.wait - 1, 0)
        if agent.active is not None or self.wait:
            return
        name = self.want(xy, yaw, target)
        if name:
            agent.trigger(name)
            self.wait = agent.remaining + self.rest


def bearing_error(xy: np.ndarray, yaw: float, target: Sequence[float]) -> float:
    """The bearing to ``target`` minus the direction ``yaw`` (rad, wrapped to [-pi, pi)): > 0 means turn left."""
    bearing = math.atan2(target[1] - xy[1], target[0] - xy[0])
    return (bearing - yaw + math.pi) % (2 * math.pi) - math.pi


@dataclass
class GradedCommander:
    """Steer with sustained graded turns by the bearing error to the next checkpoint, as the paper's human
    chose among turns of different yaw rates: none within ``threshold`` rad, the gentle turn up to ``sharp``,
    the sharp one beyond it (the other where a method has only one). A method with turns to one side only
    turns that way round (the long way: 300 degrees left for 60 right). A command stays on at least
    ``min_steps`` before the commander may change it (no chattering on the threshold), and at most
    ``max_hold`` steps at a time (the window its edit was tuned for; then ``rest`` steps without an edit):
    held far longer than it was tuned for, an edit drives the network outside anything it was judged on."""

    names: dict[str, str]  # role (COURSE_ALIASES) -> the command's name in the method's file
    threshold: float = 0.15
    sharp: float = 0.6
    min_steps: int = 10
    max_hold: int = 10**9
    rest: int = 10
    since: int = 10**9
    resting: int = 0

    def want(self, off: float) -> str | None:
        if abs(off) <= self.threshold:
            return None
        for side in (("left", "right") if off > 0 else ("right", "left")):
            order = (f"turn_{side}_sharp", f"turn_{side}") if abs(off) > self.sharp else (f"turn_{side}", f"turn_{side}_sharp")
            found = next((self.names[r] for r in order if r in self.names), None)
            if found:
                return found
        return None

    def step(self, agent: CommandedAgent, xy: np.ndarray, yaw: float, target: Sequence[float]) -> None:
        self.since += 1
        if self.resting:
            self.resting -= 1
            if not self.resting:
                self.since = 10**9  # rested: free to turn again at once
            return
        if agent.active is not None and self.since >= self.max_hold:
            agent.cancel()
            self.since, self.resting = 0, self.rest - 1  # this step is the first of the rest
            return
        name = self.want(bearing_error(xy, yaw, target))
        if name == agent.active or self.since < self.min_steps:
            return
        if name:
            agent.trigger(name)
        else:
            agent.cancel()
        self.since = 0


@dataclass
class HeadingPID:
    """Policy Dissection's course mode (its tracking experiment, metadriverse/policydissect): a PID on the
    heading error drives the value the turning neuron is overwritten with, every step.

    ``u = -(kp e + ki sum(e) + kd (e - e_prev))`` with ``e`` = heading - bearing (rad), the original's gains by
    default (kp 20, ki 0.01, kd 0); the neuron is set to ``base + sign u``, ``u`` clipped to +-``bound`` (the
    bound every method's edits keep). ``sign`` is the neuron's direction for a left turn.
    """

    neuron: str
    index: int
    base: float
    sign: int
    bound: float
    kp: float = 20.0
    ki: float = 0.01
    kd: float = 0.0
    total: float = 0.0
    last: float = 0.0
    value: float = 0.0

    def reset(self) -> None:
        self.total = self.last = self.value = 0.0

    def update(self, error: float) -> float:
        """The overwrite value for a heading error ``error`` (heading - bearing, rad)."""
        self.total += error
        u = -(self.kp * error + self.ki * self.total + self.kd * (error - self.last))
        self.last = error
        self.value = self.base + self.sign * float(np.clip(u, -self.bound, self.bound))
        return self.value

    def act(self, policy: Policy, obs: np.ndarray) -> np.ndarray:
        overwrite = np.full(policy.n_neurons, np.nan, np.float32)
        overwrite[self.index] = self.value
        return policy.act(obs, None, overwrite)[0]


def passed_checkpoints(path: np.ndarray, checkpoints: Sequence[Sequence[float]], radius: float) -> list[int]:
    """The course scorer: the indices into ``path`` (N, 2) at which each checkpoint was reached, in order (a
    checkpoint counts only once the ones before it are passed; within ``radius`` m of it)."""
    reached: list[int] = []
    for t, xy in enumerate(np.asarray(path, np.float64)):
        if len(reached) < len(checkpoints):
            reached += _reached(xy, t, checkpoints[len(reached)], radius)
    return reached


def _reached(xy: np.ndarray, t: int, checkpoint: Sequence[float], radius: float) -> list[int]:
    """``[t]`` if ``xy`` is within ``radius`` of ``checkpoint``, else ``[]``: the one rule of the course scorer."""
    return [t] if np.linalg.norm(np.asarray(xy, np.float64) - np.asarray(checkpoint, np.float64)) < radius else []


def _course_names(agent: CommandedAgent | None, method: str) -> dict[str, str]:
    if agent is None:
        return {}
    names = {want: next((n for n in aliases if n in agent.names), None) for want, aliases in COURSE_ALIASES.items()}
    if not any(names.values()):
        raise XNeuronError(f"method {method!r} has no turn_left or turn_right command (nor locomotion_turn_left/right)")
    return {k: v for k, v in names.items() if v}


def course_episode(
    env: Env,
    policy: Policy,
    agent: CommandedAgent | HeadingPID | None,
    seed: int,
    checkpoints: Sequence[Sequence[float]],
    radius: float,
    max_steps: int,
    threshold: float = 0.3,
    method: str = "",
    rest: int = 10,
    frames: list | None = None,
    every: int = 2,
    max_hold: int = 10**9,
) -> dict:
    """One episode: until every checkpoint is passed, the body falls (the env ends it) or ``max_steps``.

    ``agent``: a method's commands (a sustained one is steered by :class:`GradedCommander`, pulses by
    :class:`CourseCommander`), Policy Dissection's :class:`HeadingPID`, or None (the original policy).
    ``path`` (steps+1, 2) is the torso's xy after reset and after each step; ``reached_at`` the step
    (index into ``path``) at which each checkpoint passed was reached. ``frames``, if given, collects a
    rendered frame every ``every`` steps (the env must render to arrays).
    """
    commander = None
    if isinstance(agent, CommandedAgent):
        names = _course_names(agent, method)
        held = any(agent.commands.commands[n].sustained for n in names.values())
        commander = GradedCommander(names, max_hold=max_hold, rest=rest) if held else CourseCommander(names, threshold, rest)
        agent.cancel()
    elif isinstance(agent, HeadingPID):
        agent.reset()
    obs, count, reward, done = env.reset(seed), _Count(), 0.0, False
    path, reached = [position(env)], []
    while len(path) <= max_steps and len(reached) < len(checkpoints):
        target = checkpoints[len(reached)]
        if commander is not None:
            commander.step(agent, path[-1], travel_heading(path, env), target)
            action = agent.act(obs)
            count.add(agent.applied)
        elif agent is not None:
            agent.update(-bearing_error(path[-1], travel_heading(path, env), target))
            action = agent.act(policy, obs)
            count.add(None)
        else:
            action = policy.act(obs)[0]
        obs, r, done, _ = env.step(action)
        reward += r
        path.append(position(env))
        if frames is not None and (len(path) - 1) % every == 0:
            from xneuron_cli.video import frame

            viewer = getattr(getattr(env.env, "mujoco_renderer", None), "viewer", None)
            if viewer is not None:  # follow the walker
                viewer.cam.lookat[:] = env.env.data.qpos[:3]
            frames.append(frame(env))
        reached += _reached(path[-1], len(path) - 1, checkpoints[len(reached)], radius)
        if done:
            break
    xy = np.array(path)
    return {
        "seed": seed, "checkpoints": len(reached), "success": len(reached) == len(checkpoints),
        "fell": bool(done), "steps": len(path) - 1, "distance": float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()),
        "reward": reward, "commands": count.onsets, "command_steps": count.steps, "reached_at": reached, "path": xy,
    }  # fmt: skip


def course(
    policy: Policy | str,
    methods: Mapping[str, CommandsFile | HeadingPID | None],
    checkpoints: Sequence[Sequence[float]] = DEFAULT_CHECKPOINTS,
    episodes: int = 10,
    seed: int = 0,
    max_steps: int = 1000,
    radius: float = DEFAULT_RADIUS,
    threshold: float = 0.3,
    rest: int = 10,
    env: str = COURSE_ENV,
    env_kwargs: dict | None = None,
    video: tuple[str, str | Path] | None = None,
    max_hold: int = 10**9,
) -> list[dict]:
    """Table I: one row per method over the same episode seeds.

    The default course (``DEFAULT_CHECKPOINTS``, radius 1.5 m): 8 m straight ahead, then 10 m at 53 deg
    to the right, then 8 m straight on at 0 deg (53 deg back to the left); 26 m in all, sized for the
    bundled ant-forward. Measured with the current one (step 266,156; seed 7, 6 episodes, 1000 steps):
    alone it passes x = 8 m within 0.9 m of the axis and reaches the first checkpoint in 6 of 6
    episodes, never the second (it walks on straight, 72-133 m), falling in 1 of 6. (The first course,
    6.5 m at radius 0.75 m, was sized for an earlier, weaker walker; the walker bundled for a while in
    between, step 228,168, was 1.2-1.8 m to the side at x = 8 m and missed the first checkpoint alone in
    3 of 4 episodes.) Another walker may need another course: pass ``checkpoints`` and ``radius``.

    A method is a commands file (its turns pulsed, or held while wanted if they are sustained), a
    :class:`HeadingPID` (Policy Dissection's tracking mode) or None (the original policy).

    Row: mean ``checkpoints`` passed (in order), ``success_rate`` (all passed), mean ``distance``
    travelled (path length of the torso in the ground plane, m), mean ``reward`` (the env's), ``falls``
    (episodes the env ended: the body fell), mean ``commands`` issued, each episode in ``per_episode``
    (without its path), and ``paths``: each episode's torso xy, for plots. ``video`` ``(method, file)``
    films that method's first episode (a second, rendering run of it) into an mp4.
    """
    checkpoints = _checkpoints(checkpoints)
    if episodes < 1 or max_steps < 1 or radius <= 0:
        raise XNeuronError(f"episodes and max_steps must be at least 1 and radius positive, got {episodes}, {max_steps}, {radius}")
    sim = make_env(env, env_kwargs or {})
    try:
        model = getattr(sim.env, "model", None)
        if model is None or not model.njnt or int(model.jnt_type[0]) != 0:  # 0: mjJNT_FREE
            raise XNeuronError(f"the checkpoint course needs a MuJoCo walker with a free root joint (e.g. {COURSE_ENV}), not {env}")
        pol = _policy(policy, sim)
        pids = {name: m for name, m in methods.items() if isinstance(m, HeadingPID)}
        agents = {**_agents(pol, {k: v for k, v in methods.items() if k not in pids}, env), **pids}
        rows = []
        for method in methods:
            agent = agents[method]
            runs = [
                course_episode(sim, pol, agent, episode_seed(seed, e), checkpoints, radius, max_steps, threshold, method, rest,
                               max_hold=max_hold)  # fmt: skip
                for e in range(episodes)
            ]
            rows.append({"method": method, **_course_means(runs, len(checkpoints)), "paths": [r["path"] for r in runs]})
    finally:
        sim.close()
    if video is not None:
        _course_video(pol, agents[video[0]], env, env_kwargs or {}, episode_seed(seed, 0), checkpoints, radius, max_steps,
                      threshold, video[0], rest, video[1], max_hold)  # fmt: skip
    return rows


def _course_video(policy: Policy, agent, env: str, env_kwargs: dict, seed: int, checkpoints, radius: float, max_steps: int,
                  threshold: float, method: str, rest: int, path: str | Path, max_hold: int = 10**9) -> Path:  # fmt: skip
    """The episode rerun in an env that renders, every other step filmed, the method and checkpoints captioned."""
    from xneuron_cli.video import caption, fps, write_mp4

    # seen from behind and above, the camera's look-at moved onto the torso at every frame (course_episode):
    # the course is tens of metres long, and gymnasium's renderer resets any tracking camera to a free one
    camera = {"distance": 9.0, "elevation": -35.0, "azimuth": 180.0}
    sim = make_env(env, {**env_kwargs, "render_mode": "rgb_array", "default_camera_config": camera})
    try:
        frames: list = []
        run = course_episode(sim, policy, agent, seed, checkpoints, radius, max_steps, threshold, method, rest, frames, every=2,
                             max_hold=max_hold)  # fmt: skip
        rate = max(fps(sim) // 2, 5)
    finally:
        sim.close()
    label = f"{method}: {run['checkpoints']}/{len(checkpoints)} checkpoints" + (", fell" if run["fell"] else "")
    return write_mp4([caption(f, [label], (30, 30, 30)) for f in frames], path, rate)


def _checkpoints(checkpoints: Sequence[Sequence[float]]) -> list[tuple[float, float]]:
    """The checkpoints as float pairs; a one-line error for anything else."""
    try:
        points = [(float(x), float(y)) for x, y in checkpoints]
    except (TypeError, ValueError):
        points = []
    if not points or not np.all(np.isfinite(points)):
        raise XNeuronError(f"checkpoints must be a non-empty list of finite (x, y) pairs in m, got {list(checkpoints)!r}")
    return points


def _course_means(runs: list[dict], total: int) -> dict:
    mean = lambda k: float(np.mean([r[k] for r in runs]))
    return {
        "episodes": len(runs), "checkpoints_total": total, "checkpoints": mean("checkpoints"),
        "success_rate": mean("success"), "distance": mean("distance"), "reward": mean("reward"),
        "falls": int(sum(r["fell"] for r in runs)), "commands": mean("commands"),
        "per_episode": [{k: v for k, v in r.items() if k != "path"} for r in runs],
    }  # fmt: skip
