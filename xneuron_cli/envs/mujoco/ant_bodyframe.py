"""``xneuron/AntBodyFrame-v0``: gymnasium's Ant that sees only body-frame quantities and walks along its heading.

Why: the paper's quadruped (ANYmal, legged_gym) observes projected gravity, body-frame velocities and joint
states, and is rewarded for walking forward only; it has no idea which way it faces, so a turning edit
turns it for good. Gymnasium's Ant observes its absolute orientation (the torso quaternion) and world-frame
velocities and is rewarded for +x speed, so a policy trained on it steers back to +x after every edit.

Observation (26 floats, all invariant to a rotation of the robot about the vertical axis):
projected gravity (3), torso height (1), torso linear velocity in the torso frame (3), torso angular
velocity in the torso frame (3), the 8 joint positions and the 8 joint velocities. Everything is read from
``qpos``/``qvel`` alone (a free joint's angular velocity is already in the body frame).

Reward: the torso's planar speed along the heading it had when the episode began (the horizontal projection
of its x axis at reset), plus Ant-v5's healthy reward and minus its control and contact costs. The policy
never sees that heading (nor any other), so it earns most by a gait that does not turn: walking forward,
as legged_gym's forward-only ANYmal is trained to. Rewarding the speed along the body's *current* heading
instead let gaits that spin pay: measured at 90k-190k SAC steps, every run circled at 0.4-0.55 rad/s while
walking 2.4-3.1 m/s along its current heading, with a straight-walking bonus (``straight_weight``, a
kernel on the yaw rate averaged over ``drift_seconds``, like legged_gym's zero yaw-rate command; off by
default), a yaw-rate cost (``yaw_rate_cost_weight``, off) and a cost on the heading's turn away from the initial
one (``heading_cost_weight`` times 1 - cos of that angle, off) kept as options. Costs that make a step's
reward negative taught falling instead (a cost of 10 x the averaged yaw rate squared: 5 falls in 5 at 40k
steps). ``heading_reward="current"`` restores the current-heading reward. There is no turning reward.
Termination is Ant-v5's (torso height outside [0.2, 1.0]).

Mirror symmetry: the body is symmetric under the reflection y -> -y of its own frame (its sagittal plane), which
swaps legs 1 and 4 (front) and 2 and 3 (back), flips the hips' angles and keeps the ankles'. ``MIRROR_OBSERVATION``
and ``MIRROR_ACTION`` write that reflection on the observation and the action (a test checks it against the
simulator: the reflected state stepped with the reflected action gives the reflected observation), which is what
a mirror-equivariant actor (``xneuron_cli.training.mirror``) is built on.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.envs.mujoco.ant_v5 import AntEnv
from gymnasium.spaces import Box

from xneuron_cli.envs.mujoco.quaternion import rotations

OBSERVATION_SIZE = 26


def _signed(*pairs: tuple[int, int]) -> tuple[tuple[int, ...], tuple[float, ...]]:
    """(source index, sign) pairs -> (indices, signs): entry i of the mirrored vector is sign_i * x[index_i]."""
    return tuple(abs(i) for i, _ in pairs), tuple(float(s) for _, s in pairs)


# joints in qpos order: hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3, hip_4, ankle_4 (legs 1<->4, 2<->3; hips flip)
_JOINTS = ((6, -1), (7, 1), (4, -1), (5, 1), (2, -1), (3, 1), (0, -1), (1, 1))
#: The reflection y -> -y on the 26 observation floats: gravity and linear velocity are vectors (y flips), the
#: angular velocity an axial vector (x and z flip), joint positions and velocities swap legs as above.
MIRROR_OBSERVATION = _signed(
    (0, 1), (1, -1), (2, 1), (3, 1), (4, 1), (5, -1), (6, 1), (7, -1), (8, 1), (9, -1),
    *((10 + j, s) for j, s in _JOINTS), *((18 + j, s) for j, s in _JOINTS),
)  # fmt: skip
#: The same reflection on the 8 motors, in actuator order hip_4, ankle_4, hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3.
MIRROR_ACTION = _signed((2, -1), (3, 1), (0, -1), (1, 1), (6, -1), (7, 1), (4, -1), (5, 1))


def rotation(quat: np.ndarray) -> np.ndarray:
    """The 3x3 rotation matrix (body to world) of a quaternion (w, x, y, z), normalised first (a reset's noise
    leaves it off unit length until the first step)."""
    quat = np.asarray(quat, np.float64)
    return rotations(quat / np.linalg.norm(quat))


def heading(quat: np.ndarray) -> np.ndarray:
    """Unit vector of the body's x axis projected on the ground plane (its walking direction)."""
    axis = rotation(quat)[:2, 0]
    return axis / max(float(np.linalg.norm(axis)), 1e-9)


class AntBodyFrameEnv(AntEnv):
    """Ant-v5 with a body-frame observation and a walk-along-your-heading reward (module docstring)."""

    observation_mirror, action_mirror = MIRROR_OBSERVATION, MIRROR_ACTION  # what ``xneuron train --mirror`` reads

    def __init__(self, heading_reward: str = "initial", straight_weight: float = 0.0, straight_scale: float = 0.1,
                 drift_seconds: float = 1.0, yaw_rate_cost_weight: float = 0.0, heading_cost_weight: float = 0.0,
                 **kwargs: Any) -> None:  # fmt: skip
        kwargs.setdefault("include_cfrc_ext_in_observation", False)  # world-frame forces: not yaw-invariant
        super().__init__(**kwargs)
        self._straight_weight, self._straight_scale, self._yaw_rate_cost_weight = straight_weight, straight_scale, yaw_rate_cost_weight
        self._heading_cost_weight = heading_cost_weight
        self._drift_rate, self._drift = self.dt / drift_seconds, 0.0  # the averaged yaw rate: only the reward reads it
        if heading_reward not in ("initial", "current"):
            raise ValueError(f"heading_reward must be 'initial' or 'current', not {heading_reward!r}")
        self._heading_reward = heading_reward
        self._start_heading = heading(self.data.qpos[3:7])  # set at each reset: only the reward reads it
        self.observation_space = Box(low=-np.inf, high=np.inf, shape=(OBSERVATION_SIZE,), dtype=np.float64)
        self.observation_structure = {"projected_gravity": 3, "height": 1, "lin_vel": 3, "ang_vel": 3, "qpos": 8, "qvel": 8}

    def _get_obs(self) -> np.ndarray:
        qpos, qvel = self.data.qpos, self.data.qvel
        world_to_body = rotation(qpos[3:7]).T
        gravity = world_to_body @ np.array([0.0, 0.0, -1.0])
        return np.concatenate([gravity, qpos[2:3], world_to_body @ qvel[0:3], qvel[3:6], qpos[7:15], qvel[6:14]])

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        xy_before = self.data.qpos[0:2].copy()
        facing = self._start_heading if self._heading_reward == "initial" else heading(self.data.qpos[3:7])
        self.do_simulation(action, self.frame_skip)
        xy_velocity = (self.data.qpos[0:2] - xy_before) / self.dt
        forward = float(xy_velocity @ facing)
        yaw_rate = float((rotation(self.data.qpos[3:7]) @ self.data.qvel[3:6])[2])
        healthy = self.healthy_reward
        ctrl, contact = self.control_cost(action), self.contact_cost
        self._drift += (yaw_rate - self._drift) * self._drift_rate
        straight = self._straight_weight * float(np.exp(-((self._drift / self._straight_scale) ** 2)))
        yaw_cost = self._yaw_rate_cost_weight * yaw_rate**2
        heading_cost = self._heading_cost_weight * (1.0 - float(heading(self.data.qpos[3:7]) @ self._start_heading))
        reward = self._forward_reward_weight * forward + healthy + straight - ctrl - contact - yaw_cost - heading_cost
        terminated = (not self.is_healthy) and self._terminate_when_unhealthy
        info = {
            "x_position": float(self.data.qpos[0]), "y_position": float(self.data.qpos[1]),
            "forward_velocity": forward, "yaw_rate": yaw_rate, "reward_forward": forward, "reward_ctrl": -ctrl,
            "reward_contact": -contact, "reward_survive": healthy, "reward_straight": straight, "reward_yaw_rate": -yaw_cost,
            "reward_heading": -heading_cost,
        }  # fmt: skip
        if self.render_mode == "human":
            self.render()
        return self._get_obs(), reward, terminated, False, info

    def reset_model(self) -> np.ndarray:
        self._drift = 0.0
        obs = super().reset_model()
        self._start_heading = heading(self.data.qpos[3:7])
        return obs
