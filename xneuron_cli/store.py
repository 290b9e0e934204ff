"""The zarr v3 run store: one directory per run, one group per pipeline step (layout in docs/store.md).

Each step group records its full config in ``attrs["config"]`` and sets ``attrs["complete"]`` only after its
last chunk is written. Rerunning a step with the same config is a cache hit; with another config it is
refused unless forced, and forcing replaces that step and every step after it.
"""

from __future__ import annotations

import datetime as dt
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from xneuron_cli import __version__
from xneuron_cli.errors import XNeuronError

FORMAT_VERSION = 1
PIPELINE = ("rollout", "intervene", "interpret", "locate", "edit")
#: The command that (re)makes each step, for messages that tell the user what to run.
COMMANDS = {step: f"xneuron {step} --store {{store}}" for step in PIPELINE}


def _top(step: str) -> str:
    return step.split("/")[0]


def dependents(step: str) -> list[str]:
    """The steps made from ``step``; ``locate/<t>`` feeds ``edit/<t>`` only."""
    top = _top(step)
    if top == "locate":
        return [f"edit/{step.split('/', 1)[1]}"]
    return list(PIPELINE[PIPELINE.index(top) + 1 :]) if top in PIPELINE else []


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
        for name in [*dependents(step), step]:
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
