"""Shared fixtures: the external policies in ../shared (paths and helpers: ``helpers.py``)."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MUJOCO_GL", "osmesa")  # before anything imports mujoco: off-screen rendering

from helpers import external_policy  # noqa: E402


@pytest.fixture(scope="session")
def walker_npz():
    return external_policy("pd_sac_walker2d.npz")


@pytest.fixture(scope="session")
def ant_npz():
    return external_policy("pd_sac_ant.npz")


@pytest.fixture(scope="session")
def bipedal_npz():
    return external_policy("pd_sac_bipedal_walker.npz")
