"""The scripted commanders that stand in for the human in the control experiments (so the same inputs give the same
rows and every method meets the same situations), and Policy Dissection's heading PID.

Driving commander (``metadrive-like``; it reads the env's :class:`~xneuron_cli.envs.driving.adapter.Road`). Each step,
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
taken in order, each reached when the torso is within ``radius`` of it. The commander compares the bearing
to the next checkpoint with the walker's direction of travel (over the last second, :func:`travel_heading`).
A method whose turn commands are sustained is steered by :class:`GradedCommander`: no command within
0.15 rad, the gentle turn (``turn_left``/``turn_right``) up to 0.6 rad, the sharp one
(``turn_left_sharp``/``turn_right_sharp``) beyond, each held while the error asks for it (at most the window
it was tuned for), as the paper's human chose among X-neurons of different yaw rates. Pulsed commands are
steered by :class:`CourseCommander` (a pulse of the command's hold, then ``rest`` steps). Policy
Dissection's tracking mode is :class:`HeadingPID`: a PID on the heading error overwrites its turning
neuron every step (metadriverse/policydissect's tracking experiment).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from xneuron_cli.commands.agent import CommandedAgent
from xneuron_cli.commands.files import CommandsFile, check_fits
from xneuron_cli.envs import Env
from xneuron_cli.envs.driving.adapter import Road
from xneuron_cli.errors import XNeuronError
from xneuron_cli.policies import Policy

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


def neighbours(road: Road, lane: int, path: bool = False) -> tuple[Neighbour | None, Neighbour | None]:
    """Nearest (front, rear) in ``lane``; ``path`` also counts objects ahead whose width overlaps the ego's."""
    ego = road.ego
    front: Neighbour | None = None
    rear: Neighbour | None = None
    for o in road.others:
        ds = o.x - ego.x
        overlaps = path and ds >= 0 and abs(o.y - ego.y) < (o.width + ego.width) / 2
        if road.lane_of(o) != lane and not overlaps:
            continue
        n = Neighbour(max(abs(ds) - (o.length + ego.length) / 2, 0.0), o.speed * math.cos(o.heading), o.speed < 0.5)
        if ds >= 0 and (front is None or n.gap < front.gap):
            front = n
        elif ds < 0 and (rear is None or n.gap < rear.gap):
            rear = n
    return front, rear


@dataclass
class DrivingCommander:
    """The scripted driver (module docstring): ``__call__(road)`` gives this step's command or None."""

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

    def __call__(self, road: Road) -> str | None:
        """``road``: the driving env's :meth:`~xneuron_cli.envs.driving.adapter.DrivingEnv.road` after the last step."""
        self.cooldown = max(self.cooldown - 1, 0)
        lane, speed = road.lane, road.ego.speed
        if self.target is not None:
            command = self._continue_change(road, lane, speed)
            if command:
                return command
        front, _ = neighbours(road, lane)
        free = [side for side in (-1, 1) if self._free(road, lane + side, speed, front)]
        turns = [s for s in free if _turn(s) in self.names]
        if turns and not self.cooldown and speed >= self.rules.min_change_speed and self._blocked(front, speed):
            self.target, self.change_steps = lane + turns[0], 1
            return _turn(turns[0])
        path, _ = neighbours(road, lane, path=True)
        if not turns and "decelerate" in self.names and self._too_close(path, speed):
            return "decelerate"
        return "accelerate" if self._speed_up(path, speed) else None

    def _speed_up(self, front: Neighbour | None, speed: float) -> bool:
        r = self.rules
        clear = front is None or front.gap > r.clear_ahead
        limit = r.low_speed + (r.speed_margin if self.accelerating else 0.0)
        self.accelerating = "accelerate" in self.names and clear and speed < limit
        return self.accelerating

    def _continue_change(self, road: Road, lane: int, speed: float) -> str | None:
        target = self.target
        assert target is not None
        if lane == target:
            self.target = None
            return None
        if self.change_steps >= self.rules.max_change_steps or not self._safe(road, target, speed):
            self.target, self.cooldown = None, self.rules.cooldown
            return None
        self.change_steps += 1
        return _turn(target - lane)

    def _blocked(self, front: Neighbour | None, speed: float) -> bool:
        r = self.rules
        if front is None or not (front.static or front.speed < r.slow_speed):
            return False
        return front.gap < max(r.trigger_gap + r.trigger_time * max(speed - front.speed, 0.0), r.follow_gap)

    def _safe(self, road: Road, lane: int, speed: float) -> bool:
        """Nothing in ``lane`` within the safe gap ahead, nor behind (more if it is faster than the ego)."""
        if not 0 <= lane < road.lanes:
            return False
        r = self.rules
        front, rear = neighbours(road, lane)
        if front is not None and front.gap < r.gap_ahead:
            return False
        return rear is None or rear.gap >= r.gap_behind + r.rear_time * max(rear.speed - speed, 0.0)

    def _free(self, road: Road, lane: int, speed: float, current: Neighbour | None) -> bool:
        """Safe, and better than the current lane: its leader is farther than the current one by ``better_by``."""
        if not self._safe(road, lane, speed):
            return False
        front, _ = neighbours(road, lane)
        return front is None or current is None or front.gap >= current.gap + self.rules.better_by

    def _too_close(self, front: Neighbour | None, speed: float) -> bool:
        if front is None:
            return False
        closing = speed - front.speed
        room = max(front.gap - self.rules.stop_margin, 0.1)
        return closing > 0 and closing**2 / (2 * room) > self.rules.brake_decel


def _turn(side: int) -> str:
    return "turn_left" if side < 0 else "turn_right"


# --------------------------------------------------------------------------------------------- course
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
    return env.root_yaw()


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
    held far longer than it was tuned for, an edit drives the network outside anything it was judged on.
    No command is given before step ``start`` (where the window it was tuned on starts: a walker still
    getting up to speed was never tuned on)."""

    names: dict[str, str]  # role (COURSE_ALIASES) -> the command's name in the method's file
    threshold: float = 0.15
    sharp: float = 0.6
    min_steps: int = 10
    max_hold: int = 10**9
    rest: int = 10
    start: int = 0
    since: int = 10**9
    resting: int = 0
    t: int = 0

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
        self.t += 1
        if self.t <= self.start:
            return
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


# --------------------------------------------------------------------------------------------- methods
def agents(policy: Policy, methods: Mapping[str, CommandsFile | None], env_spec: str) -> dict[str, CommandedAgent | None]:
    """Each method's agent: its commands on ``policy`` (checked to fit the env and weights), or None (the original
    policy, which gets no commands)."""
    if not methods:
        raise XNeuronError("name at least one method, e.g. {'original': None, 'X-neuron': commands}")
    made: dict[str, CommandedAgent | None] = {}
    for name, commands in methods.items():
        if commands is not None and not isinstance(commands, CommandsFile):
            raise XNeuronError(f"method {name!r}: give a CommandsFile (commands.files.load_commands) or None, not {type(commands).__name__}")
        if commands is not None:
            check_fits(commands, f"method {name!r}", env_spec, policy)
        made[name] = None if commands is None else CommandedAgent(policy, commands)
    return made


@dataclass
class CommandCount:
    """Command onsets (the paper's human involvement) and steps with a command on."""

    last: str | None = None
    onsets: int = 0
    steps: int = 0

    def add(self, command: str | None) -> None:
        self.onsets += bool(command) and command != self.last
        self.steps += bool(command)
        self.last = command
