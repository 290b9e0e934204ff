"""Orientation from a free joint's quaternion (w, x, y, z), batched: the one place the formulas are written.

Every function takes ``(..., 4)`` unit quaternions (MuJoCo keeps a free joint's quaternion unit once it has stepped;
normalise one set by hand first) and works on any leading shape, a single quaternion included.
"""

from __future__ import annotations

import numpy as np


def rotations(quat: np.ndarray) -> np.ndarray:
    """Rotation matrices (body to world) ``(..., 3, 3)``."""
    quat = np.asarray(quat, np.float64)
    w, x, y, z = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
    out = np.empty((*quat.shape[:-1], 3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    out[..., 2, 0], out[..., 2, 1], out[..., 2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    return out


def roll_pitch(quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Roll (about x) and pitch (about y), ZYX convention."""
    quat = np.asarray(quat, np.float64)
    w, x, y, z = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    return roll, pitch


def yaw(quat: np.ndarray) -> np.ndarray:
    """Yaw (rad, counter-clockwise from +x): the direction of the body's x axis projected on the ground."""
    quat = np.asarray(quat, np.float64)
    w, x, y, z = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
