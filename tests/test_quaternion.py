"""The orientation formulas (``xneuron_cli.envs.mujoco.quaternion``) against scipy's independent implementation."""

from __future__ import annotations

import numpy as np
import pytest

from xneuron_cli.envs.mujoco.ant_bodyframe import heading, rotation
from xneuron_cli.envs.mujoco.quaternion import roll_pitch, rotations, yaw

Rotation = pytest.importorskip("scipy.spatial.transform").Rotation


@pytest.fixture
def quats() -> np.ndarray:
    q = np.random.default_rng(0).standard_normal((200, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _scipy(q: np.ndarray):
    return Rotation.from_quat(q[:, [1, 2, 3, 0]])  # scipy puts the scalar last


def test_rotations_yaw_roll_and_pitch_match_scipy(quats):
    np.testing.assert_allclose(rotations(quats), _scipy(quats).as_matrix(), atol=1e-12)
    z, y, x = _scipy(quats).as_euler("ZYX").T  # intrinsic yaw, pitch, roll
    np.testing.assert_allclose(yaw(quats), z, atol=1e-9)
    roll, pitch = roll_pitch(quats)
    np.testing.assert_allclose(pitch, y, atol=1e-9)
    np.testing.assert_allclose(roll, x, atol=1e-9)


def test_one_quaternion_gives_the_same_as_a_batch(quats):
    assert rotations(quats[3]).shape == (3, 3) and np.array_equal(rotations(quats[3]), rotations(quats)[3])
    assert float(yaw(quats[3])) == yaw(quats)[3]


def test_the_ants_rotation_normalises_and_its_heading_is_the_yaw(quats):
    off_unit = quats[:5] * 1.07  # a reset's noise leaves the quaternion off unit length until the first step
    for q, unit in zip(off_unit, quats[:5]):
        np.testing.assert_allclose(rotation(q), rotations(unit), atol=1e-12)
        h = heading(unit)
        assert np.arctan2(h[1], h[0]) == pytest.approx(float(yaw(unit)), abs=1e-9)
