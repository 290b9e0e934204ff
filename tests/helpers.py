"""Test helpers: run the real CLI in a subprocess and snapshot a store's files."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path


def cli(*args: str, check: bool = False, timeout: float = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy"}
    proc = subprocess.run(
        [sys.executable, "-m", "xneuron_cli.cli", *map(str, args)], capture_output=True, text=True, env=env, timeout=timeout
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"xneuron {' '.join(map(str, args))} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc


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
        if done_path.exists():
            count = int(zarr.open_array(str(done_path), mode="r")[:].sum())
            if count >= at_least:
                break
        time.sleep(0.05)
    return count
