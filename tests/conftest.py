"""Shared fixtures: paths, the external policies in ../shared, and small stores built once per session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MUJOCO_GL", "osmesa")  # before anything imports mujoco: off-screen rendering

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "external-policies"
TARGETS = ROOT / "examples" / "targets"


def external_policy(name: str) -> Path:
    """A policy from ../shared/external-policies; skipped when absent, failing under XNEURON_REQUIRE_SHARED=1."""
    path = SHARED / name
    if not path.exists():
        reason = f"{path} is absent (it lives in the project's ../shared, not in a user's clone)"
        if os.environ.get("XNEURON_REQUIRE_SHARED") == "1":
            pytest.fail(reason + " and XNEURON_REQUIRE_SHARED=1")
        pytest.skip(reason)
    return path


@pytest.fixture(scope="session")
def walker_npz() -> Path:
    return external_policy("pd_sac_walker2d.npz")


@pytest.fixture(scope="session")
def ant_npz() -> Path:
    return external_policy("pd_sac_ant.npz")


@pytest.fixture(scope="session")
def bipedal_npz() -> Path:
    return external_policy("pd_sac_bipedal_walker.npz")


ANT_KWARGS = {"use_contact_forces": True}
