"""The zarr v3 run store: one directory per run, one group per pipeline step (layout in docs/store.md).

Each step group records its full config in ``attrs["config"]`` and sets ``attrs["complete"]`` only after its
last chunk is written. Rerunning a step with the same config is a cache hit; with another config it is
refused unless forced, and forcing replaces that step and every step after it.
"""

from __future__ import annotations

import datetime as dt
import errno
import fcntl
import json
import os
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from xneuron_cli import __version__
from xneuron_cli.errors import XNeuronError

FORMAT_VERSION = 1
PIPELINE = ("rollout", "intervene", "interpret", "locate", "edit")
#: The command that (re)makes each step, for messages that tell the user what to run.
COMMANDS = {step: f"xneuron {step} --store {{store}}" for step in (*PIPELINE, "dissect")}


def _top(step: str) -> str:
    return step.split("/")[0]


def dependents(step: str) -> list[str]:
    """The steps made from ``step``; ``locate/<t>`` feeds ``edit/<t>`` only."""
    top = _top(step)
    if top == "locate":
        return [f"edit/{step.split('/', 1)[1]}"]
    after = list(PIPELINE[PIPELINE.index(top) + 1 :]) if top in PIPELINE else []
    return [*after, "dissect"] if top == "rollout" else after


def _diff(stored: dict, wanted: dict) -> str:
    keys = sorted(set(stored) | set(wanted))
    parts = [f"{k}: {stored.get(k)!r} stored, {wanted.get(k)!r} now" for k in keys if stored.get(k) != wanted.get(k)]
    return "; ".join(parts[:3]) + ("; ..." if len(parts) > 3 else "")


class Store:
    """A run store on disk. ``Store(path)`` opens or creates it; a foreign or newer store is refused."""

    def __init__(self, path: str | Path, create: bool = True) -> None:
        self.path = Path(path)
        if self.path.exists() and not self.path.is_dir():
            raise XNeuronError(f"store {self.path} is a file, not a directory; pass a new or existing store directory")
        fresh = not (self.path / "zarr.json").exists()
        if fresh and self.path.exists() and any(self.path.iterdir()):
            raise XNeuronError(f"{self.path} is a non-empty directory that is not an xneuron store; pass another --store")
        if fresh and not create:
            raise XNeuronError(f"no store at {self.path}; make one with `xneuron rollout --store {self.path} ...`")
        self._root: zarr.Group | None = None
        self.notes: list[str] = []
        self._held: set[str] = set()
        if not fresh:
            self._open()

    def _open(self) -> zarr.Group:
        """Open the store, creating it on first write: a command that fails early leaves no empty store behind."""
        if self._root is not None:
            return self._root
        fresh = not (self.path / "zarr.json").exists()
        try:
            self._root = zarr.open_group(str(self.path), mode="a", zarr_format=3)
        except (OSError, ValueError) as exc:
            raise XNeuronError(f"cannot open store {self.path}: {exc}") from None
        if fresh:
            self._root.attrs.update({"xneuron_format": FORMAT_VERSION, "xneuron_version": __version__})
        version = self._root.attrs.get("xneuron_format")
        if version != FORMAT_VERSION:
            raise XNeuronError(
                f"{self.path} has store format {version!r}, this xneuron reads format {FORMAT_VERSION}; "
                "use the xneuron version that made it or rerun the pipeline into a new store"
            )
        return self._root

    @property
    def root(self) -> zarr.Group:
        return self._open()

    # -- writers ---------------------------------------------------------------------------------------

    def _lock_path(self, step: str) -> Path:
        return self.path / ".locks" / f"{step.replace('/', '__')}.lock"

    @contextmanager
    def writing(self, step: str) -> Iterator[None]:
        """Hold ``step``'s write lock: a second writer is refused with the holder named.

        An flock is released by the kernel when its holder dies, so a lock left by a killed process is
        simply taken over; the note says whose it was.
        """
        self.path.mkdir(parents=True, exist_ok=True)
        if not os.access(self.path, os.W_OK):
            raise XNeuronError(f"store {self.path} is read-only; pass a writable --store (or copy it elsewhere)")
        lock_path = self._lock_path(step)
        lock_path.parent.mkdir(exist_ok=True)
        handle = open(lock_path, "a+")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = _holder(handle.read())
            handle.close()
            raise XNeuronError(
                f"{step} in {self.path} is being written by pid {holder.get('pid', '?')} on {holder.get('host', '?')} "
                f"since {holder.get('since', '?')}; wait for it to finish or stop it"
            ) from None
        handle.seek(0)
        previous = _holder(handle.read())
        if previous.get("pid") and previous.get("pid") != os.getpid():
            self.notes.append(f"took over the {step} lock left by pid {previous['pid']} on {previous.get('host')}, which no longer runs")
        handle.seek(0)
        handle.truncate()
        handle.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "since": _now()}))
        handle.flush()
        self._held.add(step)
        try:
            yield
        finally:
            self._held.discard(step)
            handle.seek(0)
            handle.truncate()
            fcntl.flock(handle, fcntl.LOCK_UN)
            handle.close()

    def _assert_not_written(self, step: str) -> None:
        """Refuse to delete a step another process is writing."""
        lock_path = self._lock_path(step)
        if step in self._held or not lock_path.exists():
            return
        with open(lock_path, "a+") as handle:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
                fcntl.flock(handle, fcntl.LOCK_UN)
            except BlockingIOError:
                handle.seek(0)
                holder = _holder(handle.read())
                raise XNeuronError(
                    f"cannot replace {step} in {self.path}: pid {holder.get('pid', '?')} on {holder.get('host', '?')} "
                    "is writing it; wait for it to finish"
                ) from None

    @staticmethod
    def sync(array: zarr.Array, index: tuple[int, ...]) -> None:
        """fsync the chunk holding ``array[index]`` (chunks are one unit each) so a done mark never outruns its data."""
        chunk = [str(i // c) for i, c in zip(index, array.chunks)] + ["0"] * (array.ndim - len(index))
        path = Path(array.store_path.store.root) / array.path / "c" / Path(*chunk)
        for target in (path, path.parent):
            if target.exists():
                fd = os.open(target, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)

    def command(self, step: str) -> str:
        return COMMANDS[_top(step)].format(store=self.path)

    def has(self, step: str) -> bool:
        if self._root is None and not (self.path / "zarr.json").exists():
            return False
        return step in self.root and bool(self.root[step].attrs.get("complete"))

    def group(self, step: str) -> zarr.Group:
        """A complete step's group, or a one-line error saying which command makes or resumes it."""
        if not (self.path / "zarr.json").exists() or step not in self.root:
            raise XNeuronError(f"{self.path} has no {step} yet; run `{self.command(step)} ...` first")
        group = self.root[step]
        if not group.attrs.get("complete"):
            raise XNeuronError(f"{step} in {self.path} is incomplete; rerun the same `{self.command(step)} ...` to resume it")
        return group

    def begin(self, step: str, config: dict[str, Any], force: bool = False) -> tuple[zarr.Group, str]:
        """Open ``step`` for writing. Returns the group and ``"cached"``, ``"resume"`` or ``"new"``."""
        if step in self.root:
            group = self.root[step]
            stored = group.attrs.get("config")
            if stored == config and not force:
                return group, "cached" if group.attrs.get("complete") else "resume"
            if not force:
                raise XNeuronError(
                    f"{step} in {self.path} was made with another config ({_diff(stored or {}, config)}); "
                    "pass --force to replace it and the steps after it, or use another --store"
                )
        self.remove(step)
        group = self.root.create_group(step)
        group.attrs.update({"config": config, "complete": False, "started": _now()})
        return group, "new"

    def complete(self, step: str, **attrs: Any) -> None:
        """Mark ``step`` complete, after its last chunk is on disk."""
        self.root[step].attrs.update({**attrs, "complete": True, "finished": _now()})

    def remove(self, step: str) -> None:
        """Delete ``step`` and everything made from it."""
        names = [*dependents(step), step]
        for name in names:
            self._assert_not_written(name)
        for name in names:
            if name in self.root:
                del self.root[name]

    @staticmethod
    def array(group: zarr.Group, name: str, shape: tuple[int, ...], chunks: tuple[int, ...], dtype: str, fill: Any) -> zarr.Array:
        """Create an array in a fresh step group, or reopen it when resuming."""
        if name in group:
            return group[name]
        return group.create_array(name, shape=shape, chunks=chunks, dtype=dtype, fill_value=fill)

    def targets(self, step: str) -> list[str]:
        """Target names that have a ``locate`` or ``edit`` result."""
        return sorted(self.root[step].group_keys()) if step in self.root else []


def _holder(text: str) -> dict:
    try:
        value = json.loads(text) if text.strip() else {}
    except json.JSONDecodeError:
        return {}
    return value if isinstance(value, dict) else {}


def disk_full(exc: BaseException) -> bool:
    """Whether an error (or its cause) is the disk running out of space."""
    while exc is not None:
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


def to_jsonable(value: Any) -> Any:
    """numpy scalars and arrays as plain JSON values, for zarr attributes and ``--json`` output."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value
