"""Any MuJoCo-based gymnasium env, with generic attributes read from the simulator.

Attributes: the root body's linear velocity (``vel_x/y/z``) and angular velocity (``ang_vel_x/y/z``) in its
own frame, its height, roll and pitch; then in the world frame, which means the same on every walker
whatever its gait: its planar ``speed`` (the horizontal speed of the root), ``vel_forward`` and
``vel_lateral`` (the horizontal velocity along and across its ``heading``, the yaw of its x axis, left
positive), ``yaw_rate`` (about the vertical) and ``heading``; and the position of every actuated joint
(``qpos.<joint>``). The root body is the body of the model's first joint.

State: MuJoCo's ``mjSTATE_INTEGRATION`` (time, qpos, qvel, act, warm-start, controls, applied forces, ...),
which makes a restored branch continue bit for bit as the original did.

Lockstep branches (``restore_many``/``step_many``): each branch is its ``mjSTATE_INTEGRATION`` state, set
into a thread's ``MjData`` for its step and read back after it (the integration state is all a step
depends on, warm-start included, so this is exact, and 512 branches need no 512 ``MjData``: allocating
them took ~0.5 s per process). Branches are stepped by a few threads, in chunks taken by whichever thread
is free. A chunk is stepped in C where ``batch`` can build its C step (one call per chunk, the GIL
released throughout): ctrl, ``mj_step`` x frame skip and ``mj_rnePostConstraint`` as gymnasium's
``do_simulation`` does them, then the ``mjData`` fields the env's ``_get_obs`` and termination rule read
(traced once) are copied out and those two run, unchanged, on the copies. Elsewhere (the thread path) each
thread steps its chunk with the env's own methods on its own shallow copy of the gymnasium env. Either way
observations and termination are the env's by construction, and the first C step of an env is checked
against the thread path bit for bit. The rest of gymnasium's ``step`` (reward terms, info dict) costs more
Python than the physics leaves room for under the GIL (measured 130 us of 510 us per Ant step) and is not
run; an env whose termination rule is not a known one runs gymnasium's whole ``step`` on the thread path.
Every branch only touches its own state, so the result does not depend on the number of threads.
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import mujoco
import numpy as np

from xneuron_cli.envs.base import Env
from xneuron_cli.envs.mujoco import batch as mujoco_batch
from xneuron_cli.envs.mujoco.quaternion import roll_pitch, rotations

STATE = mujoco.mjtState.mjSTATE_INTEGRATION
#: Branches a lockstep thread takes at a time.
BRANCH_CHUNK = 16


#: The world-frame attributes, after the nine body-frame ones (module docstring).
WORLD_ATTRIBUTES = ("speed", "vel_forward", "vel_lateral", "yaw_rate", "heading")


def world_attributes(velocity: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """``WORLD_ATTRIBUTES`` ``(B, 5)`` from body-frame velocities ``(B, 6)`` (angular, then linear, as
    ``mj_objectVelocity`` gives them) and the body's orientation ``(B, 4)``."""
    rot = rotations(quat)
    linear = np.einsum("bij,bj->bi", rot, velocity[:, 3:])
    angular = np.einsum("bij,bj->bi", rot, velocity[:, :3])
    axis = rot[:, :2, 0]
    norm = np.linalg.norm(axis, axis=1)
    facing = np.where(norm[:, None] > 1e-9, axis / np.maximum(norm, 1e-9)[:, None], np.array([1.0, 0.0]))
    out = np.empty((len(velocity), len(WORLD_ATTRIBUTES)))
    out[:, 0] = np.hypot(linear[:, 0], linear[:, 1])
    out[:, 1] = linear[:, 0] * facing[:, 0] + linear[:, 1] * facing[:, 1]
    out[:, 2] = -linear[:, 0] * facing[:, 1] + linear[:, 1] * facing[:, 0]
    out[:, 3] = angular[:, 2]
    out[:, 4] = np.arctan2(facing[:, 1], facing[:, 0])
    return out


#: gymnasium MuJoCo envs whose ``step`` never terminates (no termination rule to call).
NEVER_TERMINATE = ("HalfCheetahEnv", "SwimmerEnv")


def termination_rule(gym_env: Any) -> Callable[[Any], bool] | None:
    """How ``gym_env.step`` decides ``terminated``, as a function of the env, or None if it is not known."""
    cls = type(gym_env)
    if isinstance(getattr(cls, "terminated", None), property):  # v4 envs
        return lambda env: bool(env.terminated)
    if isinstance(getattr(cls, "is_healthy", None), property) and hasattr(gym_env, "_terminate_when_unhealthy"):
        return lambda env: bool((not env.is_healthy) and env._terminate_when_unhealthy)  # v5 envs
    if cls.__name__ in NEVER_TERMINATE:
        return lambda env: False
    return None


def shallow_copy(env: Any) -> Any:
    """A copy of ``env`` sharing every attribute (its model included). Not ``copy.copy``: gymnasium's envs are
    ``EzPickle``, whose copy calls ``__init__`` again and compiles the model anew (a new model, tens of ms, and
    its XML's warnings printed once more)."""
    view = object.__new__(type(env))
    view.__dict__.update(env.__dict__)
    return view


def lockstep_threads() -> int:
    """Threads that step lockstep branches: ``XNEURON_THREADS``, else the cores this process may use."""
    return int(os.environ.get("XNEURON_THREADS", len(os.sched_getaffinity(0))))


class _Kinematics:
    """The raw per-branch quantities the attributes are made of, one row per branch (filled by any thread)."""

    def __init__(self, count: int, joints: int) -> None:
        self.velocity = np.zeros((count, 6))
        self.quat = np.zeros((count, 4))
        self.height = np.zeros(count)
        self.qpos = np.zeros((count, joints))


class MujocoEnv(Env):
    def __init__(self, gym_env: Any, name: str) -> None:
        super().__init__(gym_env, name)
        self.model, self.data = gym_env.unwrapped.model, gym_env.unwrapped.data
        self.root = int(self.model.jnt_bodyid[0]) if self.model.njnt else 0
        self.free_root = bool(self.model.njnt) and int(self.model.jnt_type[0]) == int(mujoco.mjtJoint.mjJNT_FREE)
        self.joints = self._actuated_joints()
        units = {int(mujoco.mjtJoint.mjJNT_HINGE): "rad", int(mujoco.mjtJoint.mjJNT_SLIDE): "m"}
        self.attribute_names = [
            "vel_x", "vel_y", "vel_z", "ang_vel_x", "ang_vel_y", "ang_vel_z", "height", "roll", "pitch",
            *WORLD_ATTRIBUTES, *[f"qpos.{mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_JOINT, j)}" for j in self.joints],
        ]  # fmt: skip
        self.attribute_units = [
            "m/s", "m/s", "m/s", "rad/s", "rad/s", "rad/s", "m", "rad", "rad",
            "m/s", "m/s", "m/s", "rad/s", "rad", *[units[int(self.model.jnt_type[j])] for j in self.joints],
        ]  # fmt: skip
        self._qpos_adr = np.array([self.model.jnt_qposadr[j] for j in self.joints], np.int64)
        self._one = _Kinematics(1, len(self.joints))
        self._state = np.empty(mujoco.mj_stateSize(self.model, STATE))
        self.state_size = self._state.size
        self._states = np.empty((0, self._state.size))  # each branch's integration state between steps
        self._threads = lockstep_threads()
        self._local = threading.local()  # each thread's own shallow copy of the env, its data swapped per branch
        self._pool: ThreadPoolExecutor | None = None
        self._terminated = termination_rule(gym_env)
        self._fields: list[str] | None = None  # what the C path copies out ([]: not used); decided on first use
        self._offsets: np.ndarray | None = None  # and where those fields are in an mjData
        self._decided = False  # whether the path is settled (the C path's first step checked against the other)
        self._first = threading.Lock()

    @property
    def attribute_mirror(self) -> tuple[tuple[int, ...], tuple[float, ...]] | None:
        """The attributes' reflection in the body's own x-z plane (y -> -y), for a body whose gymnasium env declares
        ``action_mirror`` (the joints' reflection, in actuator order, as ``self.joints`` is): lateral velocity,
        roll, the x and z angular velocities, yaw rate and heading change sign; each joint's angle becomes its
        mirror joint's, with the action's sign. A test checks it on reflected simulator states."""
        action = getattr(self.env.unwrapped, "action_mirror", None)
        if action is None or len(action[0]) != len(self.joints):
            return None
        body = (1, -1, 1, -1, 1, -1, 1, -1, 1)  # vel_x..z, ang_vel_x..z, height, roll, pitch
        world = {"speed": 1, "vel_forward": 1, "vel_lateral": -1, "yaw_rate": -1, "heading": -1}
        fixed = len(body) + len(WORLD_ATTRIBUTES)
        index = [*range(fixed), *(fixed + j for j in action[0])]
        return tuple(index), (*map(float, body), *(float(world[n]) for n in WORLD_ATTRIBUTES), *map(float, action[1]))

    # -- where the walker is: the course's commanders and camera ------------------------------------------------

    def root_position(self) -> np.ndarray:
        """The root body's (x, y) in the world (m): its free joint's position."""
        return np.array(self.data.qpos[:2], np.float64)

    def root_yaw(self) -> float:
        """The root body's yaw (rad, counter-clockwise from +x) from its free joint's quaternion (w, x, y, z).

        ``quaternion.yaw``'s formula on one quaternion, with ``math.atan2``: numpy's ``arctan2`` rounds 1 in 20 of
        these a bit apart, and the course's commanders read this yaw, so changing it would move recorded runs."""
        w, x, y, z = self.data.qpos[3:7]
        return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))

    def follow(self) -> None:
        """Point the off-screen camera at the root body (a video of a walker that would leave the frame)."""
        viewer = getattr(getattr(self.env, "mujoco_renderer", None), "viewer", None)
        if viewer is not None:
            viewer.cam.lookat[:] = self.data.qpos[:3]

    def _actuated_joints(self) -> list[int]:
        """Hinge and slide joints driven by an actuator, in actuator order, each once."""
        joints: list[int] = []
        for a in range(self.model.nu):
            j = int(self.model.actuator_trnid[a, 0])
            scalar = int(self.model.jnt_type[j]) in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
            if int(self.model.actuator_trntype[a]) == int(mujoco.mjtTrn.mjTRN_JOINT) and scalar and j not in joints:
                joints.append(j)
        return joints

    def attributes(self) -> np.ndarray:
        self._measure(self.data, self._one, 0)
        return self._assemble(self._one)[0]

    def _measure(self, d: mujoco.MjData, out: _Kinematics, row: int) -> None:
        """Fill ``out[row]`` from ``d`` after a step (MuJoCo calls, which release the GIL)."""
        m = self.model
        # Positions and velocities of bodies are derived quantities, stale after mj_step: refresh them.
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        # XBODY is the body's own frame; BODY would be its principal-inertia frame, which MuJoCo rotates for
        # bodies such as HalfCheetah's torso (a capsule along x), making vel_x read 0 while it runs.
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_XBODY, self.root, out.velocity[row], 1)
        out.quat[row] = d.xquat[self.root]
        out.height[row] = d.xpos[self.root, 2]
        out.qpos[row] = d.qpos[self._qpos_adr]

    @staticmethod
    def _assemble(k: _Kinematics) -> np.ndarray:
        """The attributes ``(B, M)`` of every row at once (the same formula for one env and for B branches)."""
        world = 9 + len(WORLD_ATTRIBUTES)
        out = np.empty((len(k.height), world + k.qpos.shape[1]))
        out[:, :3], out[:, 3:6], out[:, 6] = k.velocity[:, 3:], k.velocity[:, :3], k.height
        out[:, 7], out[:, 8] = roll_pitch(k.quat)
        out[:, 9:world] = world_attributes(k.velocity, k.quat)
        out[:, world:] = k.qpos
        return out

    def reset(self, seed: int) -> np.ndarray:
        """The env's own reset; ``XNEURON_NUDGE=x`` (tests only) then adds x to every qpos entry, a fresh draw of the
        same chaos as another CPU's rounding gives (docs/results-notes.md), on any machine."""
        obs = super().reset(seed)
        nudge = float(os.environ.get("XNEURON_NUDGE") or 0.0)
        if nudge:
            raw = self.env.unwrapped
            raw.set_state(self.data.qpos + nudge, self.data.qvel)
            obs = np.asarray(raw._get_obs(), np.float32).ravel()
        return obs

    def snapshot(self) -> np.ndarray:
        mujoco.mj_getState(self.model, self.data, self._state, STATE)
        return self._state.copy()

    def restore(self, state: np.ndarray) -> None:
        mujoco.mj_setState(self.model, self.data, state, STATE)

    # -- lockstep branches ---------------------------------------------------------------------------------

    lockstep = True

    @property
    def lanes(self) -> int:
        return 2 if self._threads > 1 else 1

    def restore_many(self, states: list[np.ndarray]) -> None:
        count = len(states)
        if len(self._states) < count:
            self._states = np.empty((count, self.state_size))
        self._states[:count] = states

    def step_many(self, rows: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """A branch fails where it ends: gymnasium's locomotion envs end an episode only when the body falls."""
        obs, done, attributes = self._step_many(rows, actions)
        return obs, done, attributes, done

    def _step_many(self, rows: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not self._decided:
            with self._first:  # lanes may arrive together: one decides the path, the other then finds it decided
                if self._pool is None:
                    self._pool = ThreadPoolExecutor(self._threads)
                if self._fields is None:
                    self._fields = self._c_fields()
                if not self._decided:
                    result = self._check_c(rows, actions) if self._fields else None
                    self._decided = True
                    if result is not None:
                        return result
        return self._step(rows, actions, self._advance_c if self._fields else self._advance)

    def _check_c(self, rows: np.ndarray, actions: np.ndarray) -> tuple | None:
        """Step ``rows`` on the C path, and branch rows[0] on the thread path too, which must give the same
        bits; if it does not, restore the branches, say so, and use the thread path from here on (None)."""
        before = self._states[rows].copy()
        result = self._step(rows, actions, self._advance_c)
        after = self._states[rows[:1]].copy()
        self._states[rows[:1]] = before[:1]
        expected = self._step(rows[:1], actions[:1], self._advance)
        if all(np.array_equal(a[:1], b) for a, b in zip(result, expected)) and np.array_equal(after, self._states[rows[:1]]):
            self._states[rows[:1]] = after
            return result
        mujoco_batch.note(f"{self.name}: the C branch step differs from the env's own step; lockstep uses the thread path")
        self._fields = []
        self._states[rows] = before
        return None

    def _c_fields(self) -> list[str]:
        """The ``mjData`` fields to copy out for the C path (what ``_get_obs`` and termination read), or []
        where the C path is not used: no compiler or batch API, or an env whose step it cannot mirror.
        Their offsets in ``mjData`` are kept for the threads' batches."""
        fields = self._obs_fields()
        loaded = mujoco_batch.libraries()
        self._offsets = mujoco_batch.field_offsets(self.model, fields) if fields is not None else None
        if self._offsets is not None and not isinstance(loaded, str):
            return fields
        why = loaded if isinstance(loaded, str) else f"{self.name}'s step or observation does more than the C step mirrors"
        mujoco_batch.note(f"lockstep branches use the slower thread path, to the same results: {why}")
        return []

    def _obs_fields(self) -> list[str] | None:
        """The ``mjData`` fields the env's ``_get_obs`` and termination rule read (traced on one real step)."""
        if self._terminated is None:
            return None
        view = shallow_copy(self.env)
        view.data = mujoco.MjData(self.model)
        mujoco.mj_setState(self.model, view.data, self.snapshot(), STATE)
        view.do_simulation(np.zeros(self.model.nu), view.frame_skip)
        view.data = reads = _Reads(view.data)
        try:
            view._get_obs()
            self._terminated(view)
        except Exception:  # noqa: BLE001 -- an env that does more with its data than read arrays: the thread path serves it
            return None
        return sorted(set(reads.names))

    def _step(self, rows: np.ndarray, actions: np.ndarray, advance: Callable) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Step branches ``rows`` in chunks of ``BRANCH_CHUNK`` on the threads, each chunk by ``advance``."""
        n = len(rows)
        obs = np.empty((n, self.observation_size), np.float32)
        done = np.zeros(n, bool)
        kin = _Kinematics(n, len(self.joints))
        # small chunks, taken by whichever thread is free: a core busy with another job does not hold the step
        chunks = [slice(i, min(i + BRANCH_CHUNK, n)) for i in range(0, n, BRANCH_CHUNK)]  # fmt: skip
        list(self._pool.map(lambda part: advance(part, rows, actions, obs, done, kin), chunks))
        return obs, done, self._assemble(kin)

    def _thread_view(self, name: str, own_data: bool = True) -> Any:
        """This thread's shallow copy ``name`` of the gymnasium env, with its own ``MjData`` if ``own_data``."""
        view = getattr(self._local, name, None)
        if view is None:
            view = shallow_copy(self.env)
            if own_data:
                view.data = mujoco.MjData(self.model)
            setattr(self._local, name, view)
        return view

    def _advance(self, part: slice, rows, actions, obs, done, kin: _Kinematics) -> None:
        """Step branches ``rows[part]`` with the env's own methods, one MuJoCo call per GIL release."""
        view = self._thread_view("view")
        m, d = self.model, view.data
        for i in range(part.start, part.stop):
            state = self._states[rows[i]]
            mujoco.mj_setState(m, d, state, STATE)
            if self._terminated is None:
                o, _, terminated, truncated, _ = view.step(actions[i])
                obs[i], done[i] = np.asarray(o, np.float32).ravel(), terminated or truncated
            else:
                view.do_simulation(actions[i], view.frame_skip)
                obs[i], done[i] = np.asarray(view._get_obs(), np.float32).ravel(), self._terminated(view)
            self._measure(d, kin, i)
            mujoco.mj_getState(m, d, state, STATE)

    def _advance_c(self, part: slice, rows, actions, obs, done, kin: _Kinematics) -> None:
        """The same for a chunk in one C call with the GIL released (``mujoco_batch``), then the env's own
        ``_get_obs`` and termination on the fields the call copied out."""
        batch = getattr(self._local, "batch", None)
        if batch is None:
            batch = self._local.batch = mujoco_batch.BranchBatch(
                self.model, BRANCH_CHUNK, self._fields, self._offsets, self.env.frame_skip, self.root, self._qpos_adr
            )
        ids, k = rows[part], part.stop - part.start
        batch.state[:k] = self._states[ids]
        batch.step(k, actions[part])
        self._states[ids] = batch.state[:k]
        view, terminated = self._thread_view("reader", own_data=False), self._terminated  # data: each branch's copied-out fields
        for j in range(k):
            view.data = batch.rows[j]
            obs[part.start + j], done[part.start + j] = np.asarray(view._get_obs(), np.float32).ravel(), terminated(view)
        kin.velocity[part], kin.quat[part] = batch.velocity[:k], batch.quat[:k]
        kin.height[part], kin.qpos[part] = batch.height[:k], batch.qpos[:k]


class _Reads:
    """Stands in for an ``MjData`` and records the fields read through it."""

    def __init__(self, data: mujoco.MjData) -> None:
        self._data, self.names = data, []

    def __getattr__(self, name: str) -> Any:
        self.names.append(name)
        return getattr(self._data, name)
