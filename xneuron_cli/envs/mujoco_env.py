"""Any MuJoCo-based gymnasium env, with generic attributes read from the simulator.

Attributes: the root body's linear velocity (``vel_x/y/z``) and angular velocity (``ang_vel_x/y/z``;
``ang_vel_z`` is the yaw rate) in its own frame, its height, roll and pitch, and the position of every
actuated joint (``qpos.<joint>``). The root body is the body of the model's first joint.

State: MuJoCo's ``mjSTATE_INTEGRATION`` (time, qpos, qvel, act, warm-start, controls, applied forces, ...),
which makes a restored branch continue bit for bit as the original did.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from xneuron_cli.envs.base import Env

STATE = mujoco.mjtState.mjSTATE_INTEGRATION


def roll_pitch(quat: np.ndarray) -> tuple[float, float]:
    """Roll (about x) and pitch (about y) of a unit quaternion (w, x, y, z), ZYX convention."""
    w, x, y, z = quat
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    return float(roll), float(pitch)


class MujocoEnv(Env):
    def __init__(self, gym_env: Any, name: str) -> None:
        super().__init__(gym_env, name)
        self.model, self.data = gym_env.unwrapped.model, gym_env.unwrapped.data
        self.root = int(self.model.jnt_bodyid[0]) if self.model.njnt else 0
        self.joints = self._actuated_joints()
        units = {int(mujoco.mjtJoint.mjJNT_HINGE): "rad", int(mujoco.mjtJoint.mjJNT_SLIDE): "m"}
        self.attribute_names = [
            "vel_x", "vel_y", "vel_z", "ang_vel_x", "ang_vel_y", "ang_vel_z", "height", "roll", "pitch",
            *[f"qpos.{mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_JOINT, j)}" for j in self.joints],
        ]  # fmt: skip
        self.attribute_units = [
            "m/s", "m/s", "m/s", "rad/s", "rad/s", "rad/s", "m", "rad", "rad",
            *[units[int(self.model.jnt_type[j])] for j in self.joints],
        ]  # fmt: skip
        self._velocity = np.zeros(6)
        self._state = np.empty(mujoco.mj_stateSize(self.model, STATE))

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
        m, d = self.model, self.data
        # Positions and velocities of bodies are derived quantities, stale after mj_step: refresh them.
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        # XBODY is the body's own frame; BODY would be its principal-inertia frame, which MuJoCo rotates for
        # bodies such as HalfCheetah's torso (a capsule along x), making vel_x read 0 while it runs.
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_XBODY, self.root, self._velocity, 1)
        roll, pitch = roll_pitch(d.xquat[self.root])
        qpos = [d.qpos[m.jnt_qposadr[j]] for j in self.joints]
        return np.array([*self._velocity[3:], *self._velocity[:3], d.xpos[self.root][2], roll, pitch, *qpos])

    def snapshot(self) -> np.ndarray:
        mujoco.mj_getState(self.model, self.data, self._state, STATE)
        return self._state.copy()

    def restore(self, state: np.ndarray) -> None:
        mujoco.mj_setState(self.model, self.data, state, STATE)
