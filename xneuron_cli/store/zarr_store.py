"""The zarr v3 run store: one directory per run, one group per pipeline step (layout in docs/store.md).

Each step group records its full config in ``attrs["config"]`` and sets ``attrs["complete"]`` only after its
last chunk is written. Rerunning a step with the same config is a cache hit; with another config it is
refused unless forced, and forcing replaces that step and every step after it.

Faults (docs/store.md, "Guarantees"): every file is written to a temporary name in its folder, fsynced and
renamed over the target, the folder fsynced (:class:`DurableStore`), so no reader sees half a file and a
finished write survives a power loss. Every chunk carries a crc32c checksum, so a damaged chunk is never
read as data: the step that wrote it finds it when rerun and recomputes those units. A step whose metadata
cannot be read is reported in one line with the command that recomputes it; the steps before it are kept.
"""

from __future__ import annotations

import datetime as dt
import errno
import fcntl
import json
import os
import shutil
import socket
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec
from zarr.storage import LocalStore

from xneuron_cli.errors import StaleStepError, XNeuronError, setting, step_call
from xneuron_cli.store.records import INTERPRET, INTERVENE, LOCATE, PER_TARGET, ROLLOUT, STEPS, UNIT_STEPS, RolloutInfo, dependents
from xneuron_cli.version import __version__

FORMAT_VERSION = 1


def _diff(stored: dict, wanted: dict) -> str:
    keys = sorted(set(stored) | set(wanted))
    parts = [f"{k}: {stored.get(k)!r} stored, {wanted.get(k)!r} now" for k in keys if stored.get(k) != wanted.get(k)]
    return "; ".join(parts[:3]) + ("; ..." if len(parts) > 3 else "")


#: Temporary files the store writes before a rename (``.<name>.<hex>.tmp``): a kill may leave one behind.
TMP_SUFFIX = ".xneuron-tmp"


def fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def durable_write(path: Path, data: bytes | memoryview) -> int:
    """Write ``path`` whole or not at all: a temporary file in the same folder, fsynced, renamed over it, the
    folder fsynced (a rename is atomic on POSIX; the fsyncs make it outlive a power loss)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}{TMP_SUFFIX}")
    try:
        with open(tmp, "wb") as handle:
            written = handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_path(path.parent)
    return written


class DurableStore(LocalStore):
    """zarr's local store with every write made by :func:`durable_write`."""

    async def _set(self, key: str, value: Any, exclusive: bool = False) -> None:
        import asyncio

        if not self._is_open:
            await self._open()
        self._check_writable()
        path = self.root / key
        if exclusive and path.exists():
            raise FileExistsError(path)
        await asyncio.to_thread(durable_write, path, value.as_buffer_like())

    def set_sync(self, key: str, value: Any) -> None:
        self._ensure_open_sync()
        self._check_writable()
        durable_write(self.root / key, value.as_buffer_like())


#: Every array's dimension names (zarr v3 ``dimension_names``), by step and array; ``*`` stands for a target or
#: any name. The one place the layout's dimensions are written down (docs/store.md lists the same).
DIMENSIONS = {
    "rollout/observations": ("episode", "step", "observation"),
    "rollout/actions": ("episode", "step", "action"),
    "rollout/activations": ("episode", "step", "neuron"),
    "rollout/attributes": ("episode", "step", "attribute"),
    "rollout/rewards": ("episode", "step"),
    "rollout/states": ("episode", "step", "state"),
    "rollout/length": ("episode",),
    "rollout/episode_seeds": ("episode",),
    "rollout/done": ("episode",),
    "intervene/delta": ("episode", "moment", "neuron", "attribute"),
    "intervene/t0": ("episode", "moment"),
    "intervene/done": ("episode", "moment"),
    "intervene/screen": ("episode", "moment", "neuron", "attribute"),
    "intervene/screen_done": ("episode", "moment"),
    "interpret/effect": ("neuron", "attribute"),
    "interpret/impact": ("neuron",),
    "interpret/preference": ("neuron", "attribute"),
    "interpret/preference_factor": ("neuron",),
    "interpret/scale": ("attribute",),
    "locate/*/ranking": ("rank",),
    "locate/*/distance": ("neuron",),
    "locate/*/sign": ("neuron",),
    "dissect/distance": ("neuron", "attribute"),
    "dissect/sign": ("neuron", "attribute"),
    "dissect/dominant_bin": ("attribute",),
    "edit/*/trace_edited": ("edit_episode", "edit_step", "attribute"),
    "edit/*/trace_baseline": ("edit_episode", "edit_step", "attribute"),
    "edit/*/context_edited": ("edit_episode", "context_step", "attribute"),
    "edit/*/context_baseline": ("edit_episode", "context_step", "attribute"),
    "course/paths_*": ("course_episode", "course_step", "xy"),
}
#: Coordinate arrays written beside the data in every group that has the dimension, each with its dimension.
COORDINATES = {"neuron": "neuron", "layer": "neuron", "attribute": "attribute", "unit": "attribute", "feature": "feature",
               "feature_layer": "feature", "direction": "direction", "direction_layer": "direction"}  # fmt: skip
#: The unit axis' name where the intervention worked on another kind of unit than neurons (by the step holding them).
UNIT_DIMENSION = {"features": "feature", "directions": "direction"}
#: Steps whose ``neuron`` axis is the intervention's units: ``feature`` where it intervened on other units than neurons
#: (features, steering vectors or random directions).
ON_UNITS = (INTERVENE, INTERPRET, LOCATE)


def dimensions(path: str, ndim: int) -> tuple[str, ...]:
    """The dimension names of the array at ``path`` (``step/.../name``) in the layout, else generic ones."""
    parts = path.strip("/").split("/")
    for pattern, dims in DIMENSIONS.items():
        keys = pattern.split("/")
        if len(keys) == len(parts) and all(k == p or k == "*" or (k.endswith("*") and p.startswith(k[:-1])) for k, p in zip(keys, parts)):
            if len(dims) == ndim:
                return dims
    return tuple(f"{parts[-1]}_{k}" for k in range(ndim))


#: Arrays up to this size are kept in memory by :meth:`Store.read` once read.
READ_CACHE_BYTES = 64 * 2**20

#: New arrays: zarr's default compression, then a crc32c of every chunk (a damaged chunk fails to decode).
CODECS = (ZstdCodec(level=0, checksum=False), Crc32cCodec())


def is_damage(exc: BaseException) -> bool:
    """Whether an error is zarr failing to decode a chunk or parse metadata (a damaged file)."""
    text = str(exc)
    return isinstance(exc, (ValueError, RuntimeError)) and (
        "checksum do not match" in text or "decompression error" in text or isinstance(exc, json.JSONDecodeError)
    )


def _leftovers_only(path: Path) -> bool:
    """Whether a folder holds nothing but what xneuron makes before a store's root metadata (a kill between
    the two): old in-store locks and temporary files."""
    return all(p.name == ".locks" or p.name.endswith(TMP_SUFFIX) for p in path.iterdir())


class Store:
    """A run store on disk. ``Store(path)`` opens or creates it; a foreign or newer store is refused."""

    def __init__(self, path: str | Path, create: bool = True, replace_stale: bool | Callable[[str], bool] = False,
                 consolidate_every: float = 0.0) -> None:  # fmt: skip
        """``replace_stale``: a step stored with another config is replaced rather than refused (``evaluate
        --update``: its results are derived, so a changed setting recomputes just the results it changes); a
        function of the step's name says it for some steps only.
        ``consolidate_every``: seconds between refreshes of the root's consolidated metadata (0: after every
        step). A store that completes hundreds of small steps (evaluate's results) refreshes it every few
        seconds and once more when its writer calls :meth:`consolidate_pending` at the end; each refresh reads
        every member's metadata, so refreshing after each step grows quadratically."""
        self.path = Path(path)
        self.replace_stale = replace_stale
        self.consolidate_every = consolidate_every
        self._consolidated_at = -np.inf  # time.monotonic() of this Store's last refresh
        self._pending = False  # a step completed since then
        # complete steps' groups and small arrays, as read by this Store: they change only through its own
        # writes, each of which forgets them (a step's group is checked once, not on every read)
        self._groups: dict[str, zarr.Group] = {}
        self._arrays: dict[tuple[str, str], np.ndarray] = {}
        self.replaced: list[str] = []  # the steps replaced because they were made with another config
        if self.path.exists() and not self.path.is_dir():
            raise XNeuronError(f"store {self.path} is a file, not a directory; pass a new or existing store directory")
        fresh = not (self.path / "zarr.json").exists()
        if fresh and self.path.exists() and any(self.path.iterdir()) and not _leftovers_only(self.path):
            raise XNeuronError(f"{self.path} is a non-empty directory that is not an xneuron store; pass another {setting('store')}")
        if fresh and not create:
            raise XNeuronError(f"no store at {self.path}; make one with `{step_call('rollout', store=self.path, rest='...')}`")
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
        if not fresh:
            self._repair_root()
        try:
            # consolidated metadata is written for readers such as xarray (:meth:`complete`); xneuron reads the
            # members themselves, which are always current
            # a new store's root is written once, with its format: a kill between creating it and marking it
            # would leave a store that no later run opens
            attrs = {"xneuron_format": FORMAT_VERSION, "xneuron_version": __version__} if fresh else None
            self._root = zarr.open_group(store=DurableStore(self.path), mode="a", zarr_format=3, use_consolidated=False, attributes=attrs)
        except (OSError, ValueError) as exc:
            raise XNeuronError(f"cannot open store {self.path}: {exc}") from None
        version = self._root.attrs.get("xneuron_format")
        if version != FORMAT_VERSION:
            raise XNeuronError(
                f"{self.path} has store format {version!r}, this xneuron reads format {FORMAT_VERSION}; "
                "use the xneuron version that made it or rerun the pipeline into a new store"
            )
        return self._root

    def _repair_root(self) -> None:
        """A root ``zarr.json`` that does not parse (a torn write, a power loss) holds nothing but the store's
        format, which is rewritten; every step below it is intact and kept."""
        meta = self.path / "zarr.json"
        try:
            json.loads(meta.read_bytes())
            return
        except (ValueError, UnicodeDecodeError):
            pass
        attrs = {"xneuron_format": FORMAT_VERSION, "xneuron_version": __version__}
        durable_write(meta, json.dumps({"zarr_format": 3, "node_type": "group", "attributes": attrs}).encode())
        self.notes.append(f"repaired the unreadable root metadata of {self.path} (its steps are kept)")

    def _repair_parents(self, step: str) -> None:
        """The folders between the root and a nested step (``locate`` of ``locate/turn_left``) are plain groups
        with no attributes of xneuron's: one whose metadata does not parse is rewritten (nothing is lost)."""
        parts = step.split("/")[:-1]
        for k in range(1, len(parts) + 1):
            meta = self.path.joinpath(*parts[:k], "zarr.json")
            if not meta.exists():
                return
            try:
                json.loads(meta.read_bytes())
            except (ValueError, UnicodeDecodeError):
                durable_write(meta, json.dumps({"zarr_format": 3, "node_type": "group", "attributes": {}}).encode())
                self._forget()
                self.notes.append(f"repaired the unreadable metadata of {'/'.join(parts[:k])} in {self.path}")

    @property
    def root(self) -> zarr.Group:
        return self._open()

    def _forget(self, *steps: str, reopen: bool = True) -> None:
        """Drop what this Store has read of ``steps`` and the steps below them (none given: of every step), after a
        write to them; ``reopen``: reopen the root too (zarr caches what it has seen)."""
        if reopen:
            self._root = None
        hit = lambda step: not steps or any(step == s or step.startswith(s + "/") for s in steps)  # noqa: E731
        self._groups = {k: g for k, g in self._groups.items() if not hit(k)}
        self._arrays = {k: a for k, a in self._arrays.items() if not hit(k[0])}

    def _step_group(self, step: str) -> zarr.Group | None:
        """``step``'s group (None if there is none), or a one-line error when its metadata is damaged."""
        if not (self.path / "zarr.json").exists():
            return None
        self._repair_parents(step)
        try:
            if step not in self.root:
                return None
            group = self.root[step]
            for _ in group.members(max_depth=None):  # every array's metadata below it parses
                pass
            return group
        except (ValueError, UnicodeDecodeError) as exc:
            if not is_damage(exc) and not isinstance(exc, UnicodeDecodeError):
                raise
            raise self.damaged(step, "its metadata cannot be read") from None

    def damaged(self, step: str, what: str) -> XNeuronError:
        return XNeuronError(
            f"{step} in {self.path} is damaged ({what}); `{self.command(step, force=True)}` recomputes it and the steps after "
            "it, and keeps the steps before it"
        )

    # -- writers ---------------------------------------------------------------------------------------

    def _lock_path(self, step: str) -> Path:
        """Locks live beside the store (``.<name>.locks/``), not inside it: zarr and xarray see only the store."""
        return self.path.parent / f".{self.path.name}.locks" / f"{step.replace('/', '__')}.lock"

    @contextmanager
    def writing(self, step: str) -> Iterator[None]:
        """Hold ``step``'s write lock: a second writer is refused with the holder named.

        An flock is released by the kernel when its holder dies, so a lock left by a killed process is
        simply taken over; the note says whose it was.
        """
        self.path.mkdir(parents=True, exist_ok=True)
        if not os.access(self.path, os.W_OK):
            raise XNeuronError(f"store {self.path} is read-only; pass a writable {setting('store')} (or copy it elsewhere)")
        lock_path = self._lock_path(step)
        lock_path.parent.mkdir(exist_ok=True)
        handle = open(lock_path, "a+")  # noqa: SIM115 -- held open for the whole write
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
        self._sweep(step)
        shutil.rmtree(self.path / ".locks", ignore_errors=True)  # where earlier versions kept their locks
        try:
            yield
        finally:
            self._held.discard(step)
            handle.seek(0)
            handle.truncate()
            fcntl.flock(handle, fcntl.LOCK_UN)
            handle.close()

    def _sweep(self, step: str) -> None:
        """Delete the temporary files a killed writer of ``step`` left (only its lock holder may: another
        writer's temporary file is never touched)."""
        folder = self.path / step
        if folder.is_dir():
            for tmp in folder.rglob(f"*{TMP_SUFFIX}"):
                tmp.unlink(missing_ok=True)
        for tmp in self.path.glob(f".zarr.json.*{TMP_SUFFIX}"):
            tmp.unlink(missing_ok=True)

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
        """fsync the chunk holding ``array[index]`` (chunks are one unit each) so a done mark never outruns its data.

        A store opened by :class:`Store` already fsyncs every file it writes; this covers arrays of a zarr
        store opened another way."""
        if isinstance(array.store_path.store, DurableStore):
            return
        chunk = [str(i // c) for i, c in zip(index, array.chunks)] + ["0"] * (array.ndim - len(index))
        path = Path(array.store_path.store.root) / array.path / "c" / Path(*chunk)
        for target in (path, path.parent):
            if target.exists():
                fsync_path(target)

    def command(self, step: str, **args: object) -> str:
        """The call that (re)makes ``step`` here, with ``args`` and the rest elided, for a message to name."""
        return step_call(step.split("/")[0], store=self.path, **args, rest="...")

    def has(self, step: str) -> bool:
        if self._root is None and not (self.path / "zarr.json").exists():
            return False
        group = self._step_group(step)
        return group is not None and bool(group.attrs.get("complete"))

    def group(self, step: str) -> zarr.Group:
        """A complete step's group, or a one-line error saying which command makes, resumes or repairs it."""
        if step in self._groups:
            return self._groups[step]
        group = self._step_group(step)
        if group is None:
            raise XNeuronError(f"{self.path} has no {step} yet; run `{self.command(step)}` first")
        if not group.attrs.get("complete"):
            raise XNeuronError(f"{step} in {self.path} is incomplete; rerun the same `{self.command(step)}` to resume it")
        self._groups[step] = group
        return group

    def read(self, step: str, name: str) -> np.ndarray | zarr.Array:
        """Array ``name`` of complete ``step``, read into memory once per Store (read-only) when it is at most
        :data:`READ_CACHE_BYTES`; a larger one is returned as the zarr array (slice it to read a part)."""
        key = (step, name)
        if key in self._arrays:
            return self._arrays[key]
        array = self.group(step)[name]
        if array.nbytes > READ_CACHE_BYTES:
            return array
        values = array[...]
        values.flags.writeable = False
        self._arrays[key] = values
        return values

    def begin(self, step: str, config: dict[str, Any], force: bool = False, units: tuple[str, int] | None = None) -> tuple[zarr.Group, str]:
        """Open ``step`` for writing. Returns the group and ``"cached"``, ``"resume"`` or ``"new"``.

        ``--force`` replaces a step even when its metadata is damaged (its folder is deleted outright). A step
        rerun with its own config has its chunks checked first: with ``units`` (``(done array, unit axes)``:
        the step resumes by units), the units whose chunks are damaged are marked undone and the step
        resumes; otherwise a damaged step is recomputed (the steps after it stay: the same config gives the
        same arrays)."""
        self._forget(step, reopen=False)
        status = self._begin(step, config, force)
        if status == "cached" and self._unconsolidated(step):
            self.consolidate()  # a run killed between marking the step complete and consolidating
        group = self.root[step]
        if status == "new":
            return group, status
        damaged = self._rewrite_coordinates(group, self.damaged_chunks(group))
        if not damaged:
            return group, status
        if units is None:
            shutil.rmtree(self.path / step)
            self._forget(step)
            self.notes.append(f"recomputing {step}: {len(damaged)} of its chunks were damaged")
            group = self.root.create_group(step, attributes={"config": config, "complete": False, "started": _now(), **provenance()})
            return group, "new"
        done_name, axes = units
        bad = {index[:axes] for _, index in damaged}
        done = group[done_name] if done_name in group else None
        if done is not None:
            for unit in bad:
                done[unit] = False
        group.attrs["complete"] = False
        self.notes.append(f"recomputing {len(bad)} unit(s) of {step} whose chunks were damaged")
        return group, "resume"

    def _rewrite_coordinates(self, group: zarr.Group, damaged: list[tuple[str, tuple[int, ...]]]) -> list[tuple[str, tuple[int, ...]]]:
        """Rewrite the coordinate arrays among ``damaged`` (they hold no results, only the rollout's names; a
        resumed step would never rewrite them) and return the rest."""
        dims = {COORDINATES[name] for name, _ in damaged if name in COORDINATES}
        for name, dim in COORDINATES.items():
            if dim in dims and name in group:
                del group[name]
        if dims:
            self._coordinates(group, tuple(sorted(dims)))
            self.notes.append(f"rewrote the damaged coordinate arrays of {group.path}")
        return [(name, index) for name, index in damaged if name not in COORDINATES]

    def damaged_chunks(self, group: zarr.Group) -> list[tuple[str, tuple[int, ...]]]:
        """Every chunk of ``group``'s arrays that fails to decode (checksum, truncation): ``(array, chunk index)``."""
        bad = []
        for name, array in group.arrays():
            for index in np.ndindex(*array.cdata_shape):
                try:
                    array.blocks[index]
                except (ValueError, RuntimeError) as exc:
                    if not is_damage(exc) and "size" not in str(exc):
                        raise
                    bad.append((name, index))
        return bad

    def find_damage(self) -> list[tuple[str, str]]:
        """Every step holding a chunk that fails to decode, with one such array: ``(step, array)``."""
        found = []
        for step in self._step_names():
            group = self._step_group(step) if step in self.root else None
            bad = self.damaged_chunks(group) if group is not None else []
            if bad:
                found.append((step, bad[0][0]))
        return found

    def _begin(self, step: str, config: dict[str, Any], force: bool = False) -> str:
        try:
            group = self._step_group(step)
        except XNeuronError:
            if not force:
                raise
            group = None
            self.remove(step)
        if group is not None:
            stored = group.attrs.get("config")
            if stored == config and not force:
                return "cached" if group.attrs.get("complete") else "resume"
            replace = self.replace_stale(step) if callable(self.replace_stale) else self.replace_stale
            if not force and not replace:
                raise StaleStepError(step, self.path, _diff(stored or {}, config))
            if not force:
                self.replaced.append(step)
        self.remove(step)
        group = self.root.create_group(step, attributes={"config": config, "complete": False, "started": _now(), **provenance()})  # one write
        return "new"

    def complete(self, step: str, **attrs: Any) -> None:
        """Mark ``step`` complete, after its last chunk is on disk; then refresh the root's consolidated metadata
        (every member's metadata in one document, which xarray reads in one go), or leave that to a later
        refresh within ``consolidate_every`` seconds."""
        self.root[step].attrs.update({**attrs, "complete": True, "finished": _now()})
        self._forget(step, reopen=False)
        self._pending = True
        if time.monotonic() - self._consolidated_at >= self.consolidate_every:
            self.consolidate()

    def _unconsolidated(self, step: str) -> bool:
        """Whether ``step``'s metadata changed after the root's consolidated metadata was last written (the two
        files' times: :meth:`complete` writes the step's, then the root's)."""
        try:
            return (self.path / step / "zarr.json").stat().st_mtime_ns > (self.path / "zarr.json").stat().st_mtime_ns
        except OSError:
            return False

    def consolidate(self) -> None:
        """Refresh the root's consolidated metadata from every member's own."""
        import warnings

        self._consolidated_at, self._pending = time.monotonic(), False
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", zarr.errors.ZarrUserWarning)  # "not part of the v3 specification": xarray reads it
                zarr.consolidate_metadata(DurableStore(self.path), zarr_format=3)
        except (OSError, ValueError):  # a half-written member elsewhere: the next complete consolidates again
            pass
        self._root = None  # the steps' own groups are unchanged

    def consolidate_pending(self) -> None:
        """Refresh the consolidated metadata if a step completed since its last refresh (a deferring writer's last
        call; a run killed before it is refreshed by its next cache hit, :meth:`begin`)."""
        if self._pending:
            self.consolidate()

    def copy_step(self, source: Store, step: str) -> None:
        """Copy complete ``step`` of ``source`` into this store, which has none (not even a partial one): what
        rerunning it with its config would write (the same config gives the same arrays bit for bit), without the
        work. The files are copied beside the store and renamed into it, so a kill leaves no half step."""
        if (self.path / step).exists():
            raise XNeuronError(f"{self.path} already holds {step}; copy a step only into a store without it")
        source.group(step)  # complete, or a one-line error
        with self.writing(step):
            self._open()
            staging = self._lock_path(step).parent / f"copy-{step.replace('/', '__')}-{uuid.uuid4().hex[:12]}"
            shutil.copytree(source.path / step, staging)
            for path in sorted(staging.rglob("*"), reverse=True):  # every file and folder, then the copy's root
                fsync_path(path)
            fsync_path(staging)
            (self.path / step).parent.mkdir(parents=True, exist_ok=True)
            os.rename(staging, self.path / step)
            fsync_path((self.path / step).parent)
        self._forget(step)
        self.consolidate()

    def remove(self, step: str) -> None:
        """Delete ``step`` and everything made from it."""
        names = [*dependents(step), step]
        for name in names:
            self._assert_not_written(name)
        for name in names:
            folder = self.path / name
            if folder.is_dir():  # by the file system: a step with damaged metadata cannot be deleted through zarr
                shutil.rmtree(folder)
                fsync_path(folder.parent)
                # the consolidated metadata now describes arrays that are gone: the next complete refreshes it
                # even when deferring (a replaced step's arrays may have other shapes)
                self._consolidated_at = -np.inf
        self._forget(*names)  # and reopen: zarr caches what it has seen

    def array(self, group: zarr.Group, name: str, shape: tuple[int, ...], chunks: tuple[int, ...], dtype: str, fill: Any) -> zarr.Array:
        """Create an array in a fresh step group (with its dimension names, and the coordinates of the
        neuron and attribute dimensions it uses), or reopen it when resuming."""
        dims = dimensions(f"{group.path}/{name}", len(shape))
        if "neuron" in dims and group.path.split("/")[0] in ON_UNITS and self.units_step():
            dims = tuple(UNIT_DIMENSION[self.units_step()] if d == "neuron" else d for d in dims)
        if name in group:
            array = group[name]
        else:
            array = group.create_array(name, shape=shape, chunks=chunks, dtype=dtype, fill_value=fill, compressors=CODECS,
                                       dimension_names=dims)  # fmt: skip
        self._coordinates(group, dims)  # also when resuming: a kill may have come before they were all written
        return array

    def units_step(self) -> str | None:
        """The step holding the units the store's intervention works on where they are not its neurons
        (``features`` or ``directions``: ``method/directions.py``), else None (no intervention yet, or on neurons).
        Read from the intervention's stored config, so it holds while the intervention is still being written."""
        units = self.root[INTERVENE].attrs.get("config", {}).get("units", "neurons") if INTERVENE in self.root else "neurons"
        return UNIT_STEPS[units]

    def _coordinates(self, group: zarr.Group, dims: tuple[str, ...]) -> None:
        """``neuron`` (the L:i names) with ``layer``, and ``attribute`` with its ``unit``, as 1-D arrays beside the
        data, so xarray opens each group with labelled coordinates (``ds.impact.sel(neuron="0:87")``)."""
        if ROLLOUT not in self.root or group.path == ROLLOUT and "neuron_names" not in self.root[ROLLOUT].attrs:
            return
        info = RolloutInfo.of(self.root[ROLLOUT])
        values = {}
        if "neuron" in dims:
            names = info.neuron_names
            values["neuron"] = (np.array(names, dtype=np.dtypes.StringDType()), ("neuron",))
            values["layer"] = (np.array([int(n.split(":")[0]) for n in names], np.int64), ("neuron",))
        for dim in {"feature", "direction"} & set(dims):  # the units' ``fL:k``, ``sL:target`` or ``rL:j`` names
            names = list(self.root[self.units_step()].attrs["unit_names"])
            values[dim] = (np.array(names, dtype=np.dtypes.StringDType()), (dim,))
            values[f"{dim}_layer"] = (np.array([int(n[1:].split(":")[0]) for n in names], np.int64), (dim,))
        if "attribute" in dims:
            names, units = info.attribute_names, info.attribute_units
            values["attribute"] = (np.array(names, dtype=np.dtypes.StringDType()), ("attribute",))
            values["unit"] = (np.array(units, dtype=np.dtypes.StringDType()), ("attribute",))
        for name, (data, dim) in values.items():
            if name in group:  # each one on its own: a kill between two of them (or mid-write) leaves it to write
                if np.array_equal(group[name][...], data):
                    continue
                del group[name]
            text = data.dtype.kind == "T"  # zarr's variable-length UTF-8 "string" (numpy's StringDType, not objects)
            coord = group.create_array(name, shape=data.shape, chunks=data.shape, dtype=str if text else data.dtype, compressors=CODECS,
                                       dimension_names=dim, fill_value="" if text else 0)  # fmt: skip
            coord[...] = data

    def targets(self, step: str) -> list[str]:
        """Target names that have a ``locate`` or ``edit`` result."""
        return sorted(self.root[step].group_keys()) if step in self.root else []

    def steps(self) -> list[str]:
        """The complete steps, pipeline order: ``rollout``, ..., ``locate/<target>``, ``edit/<target>``, ``dissect``."""
        if not (self.path / "zarr.json").exists():
            return []
        return [name for name in self._step_names() if self.has(name)]

    def _step_names(self) -> list[str]:
        """Every step group the store may hold, in the steps' order (records.STEPS), one per target where per target."""
        return [f"{step}/{t}" if step in PER_TARGET else step for step in STEPS
                for t in (self.targets(step) if step in PER_TARGET else [None])]  # fmt: skip

    def dataset(self, step: str) -> Any:
        """A complete step's arrays as an ``xarray.Dataset``, labelled by their dimensions and coordinates (``neuron``
        by its L:i names, ``attribute`` by name): ``store.dataset("interpret").impact.sel(neuron="0:87")``."""
        try:
            import xarray as xr
        except ImportError:
            raise XNeuronError("Store.dataset needs xarray; pip install xarray (or read arrays with Store.read)") from None
        self.group(step)  # a one-line error for a missing or incomplete step
        return xr.open_zarr(self.path, group=step, consolidated=False)

    def __repr__(self) -> str:
        return f"Store({str(self.path)!r}, steps=[{', '.join(self.steps())}])"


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


#: The environment variable holding the command line that is running: the ``xneuron`` command sets it for itself and
#: the worker processes it starts; from Python it is unset and a step records no command.
INVOKED_AS = "XNEURON_INVOKED_AS"


def provenance() -> dict[str, str | None]:
    """What a step records of how it was made: xneuron's version and the command (``None``: from Python)."""
    from xneuron_cli.version import __version__

    return {"version": __version__, "command": os.environ.get(INVOKED_AS)}


def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")

