"""Test helpers: the repository's paths, the external policies in ../shared, running the real CLI in a subprocess,
and snapshotting a store's files."""

from __future__ import annotations

import hashlib
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "external-policies"
TARGETS = ROOT / "examples" / "targets"
ANT_KWARGS = {"use_contact_forces": True}
#: The walker that falls (``tests/data/walker2d-70k-falls.zip``) falls within this many steps of an episode.
FALL_WITHIN = 1000


def falling_episode(env, policy) -> dict:
    """Episode ``episode_seed(0, 1)`` of the falling walker, recorded to its fall; asserts that it fell.

    Which step it falls at depends on the CPU's rounding (205 on one machine, 210 on another), so tests that need a
    fall find it here instead of writing the step down."""
    from xneuron_cli.method.rollout import episode_seed, run_episode

    rec = run_episode(env, policy, episode_seed(0, 1), FALL_WITHIN)
    assert rec["length"] < FALL_WITHIN, "the falling walker did not fall in this episode"
    return rec


def external_policy(name: str) -> Path:
    """A policy from ../shared/external-policies; skipped when absent, failing under XNEURON_REQUIRE_SHARED=1."""
    path = SHARED / name
    if not path.exists():
        reason = f"{path} is absent (it lives in the project's ../shared, not in a user's clone)"
        if os.environ.get("XNEURON_REQUIRE_SHARED") == "1":
            pytest.fail(reason + " and XNEURON_REQUIRE_SHARED=1")
        pytest.skip(reason)
    return path


def cli(*args: str, check: bool = False, timeout: float = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy"}
    proc = subprocess.run(
        [sys.executable, "-m", "xneuron_cli.cli", *map(str, args)], capture_output=True, text=True, env=env, timeout=timeout
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"xneuron {' '.join(map(str, args))} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc


#: A progress line on stderr when it is not a terminal (``rollout: 3 of 8 episodes, 12 s``).
PROGRESS = re.compile(r"^.+: \d+( of \d+)? \S+, \d+ s$")


def messages(stderr: str) -> list[str]:
    """stderr's lines without the blank ones and the progress lines: what a command says, errors included."""
    return [line for line in stderr.splitlines() if line.strip() and not PROGRESS.match(line)]


def tree_digest(path: Path) -> dict[str, str]:
    """sha256 of every file under ``path``: equal digests mean nothing stored was changed."""
    return {
        str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(Path(path).rglob("*")) if p.is_file()
    }


def wait_until_done(done_path: Path, at_least: int, proc: subprocess.Popen, timeout: float = 180) -> int:
    """Poll a step's ``done`` array until ``at_least`` units are marked (or ``proc`` ends); the count seen."""
    import time

    import zarr

    deadline = time.time() + timeout
    count = 0
    while time.time() < deadline and proc.poll() is None:
        if (done_path / "zarr.json").exists():  # the folder comes first: the array exists once its metadata does
            count = int(zarr.open_array(str(done_path), mode="r")[:].sum())
            if count >= at_least:
                break
        time.sleep(0.05)
    return count


def square_unit(store_path: str, unit: int) -> int:
    """A work unit for run_units tests (importable by spawned workers)."""
    return unit * unit


def nested_unit(store_path: str, unit: int) -> int:
    """A work unit that runs units of its own in worker processes (as an evaluate suite's course does)."""
    from xneuron_cli.sim.units import run_units

    return unit + sum(run_units(square_unit, store_path, [1, 2, 3], workers=2))


def sleepy_unit(store_path: str, unit: int) -> int:
    """A work unit that takes a second (so that workers are busy when a test interrupts their run), then leaves a
    file ``done-<unit>`` in ``store_path`` (so the test counts the units that ran, whatever the machine's speed)."""
    import time

    time.sleep(1.0)
    (Path(store_path) / f"done-{unit}").touch()
    return unit
