"""Lockstep MuJoCo branches stepped in C: one call per chunk of branches, the GIL released throughout.

``_branches.c`` is compiled on first use (``cc``, or ``$CC``, against the headers and library that ship
in the ``mujoco`` wheel) into ``$XNEURON_CACHE`` (default ``~/.cache/xneuron``) and loaded with ctypes. It
runs on MuJoCo's batch API (``mjbatch.h``, MuJoCo >= 4): each branch is an ``mjSTATE_INTEGRATION`` row that
the batch loads into an ``mjData``, steps as gymnasium's ``do_simulation`` does, measures, and saves back.
``env.py``'s thread path does the same in eight MuJoCo calls per branch step, each releasing and
retaking the GIL; here a chunk of 16 branches is one release, so the lockstep threads spend their time in
the physics (the env's own ``_get_obs`` and termination rule still run in Python, on the copied-out fields). Where the C path cannot be built (no compiler, an older MuJoCo) or set
``XNEURON_BRANCHES=python``, the thread path is used; both give the same bits.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import subprocess
import types
import warnings
from pathlib import Path

import mujoco
import numpy as np

SOURCE = Path(__file__).with_name("_branches.c")
_P = ctypes.c_void_p


class _Config(ctypes.Structure):
    _fields_ = [("nthread", ctypes.c_int), ("persistent", ctypes.c_ubyte)]


class _Step(ctypes.Structure):  # xnStep in _branches.c, field for field
    _fields_ = [
        ("ctrl", _P), ("frame_skip", ctypes.c_int), ("nfield", ctypes.c_int), ("offset", _P), ("size", _P),
        ("out", _P), ("root", ctypes.c_int), ("njoint", ctypes.c_int), ("qpos_adr", _P), ("velocity", _P),
        ("quat", _P), ("height", _P), ("qpos", _P),
    ]  # fmt: skip


_NOTED: set[str] = set()


def note(message: str) -> None:
    """Warn once per process that the C path is not used, unless the user chose that (``XNEURON_BRANCHES``)."""
    if message not in _NOTED and os.environ.get("XNEURON_BRANCHES", "c") != "python":
        _NOTED.add(message)
        warnings.warn(message, RuntimeWarning, stacklevel=3)


def cache_dir() -> Path:
    return Path(os.environ.get("XNEURON_CACHE") or Path.home() / ".cache" / "xneuron")


def _libmujoco() -> Path:
    """The MuJoCo library the ``mujoco`` package loaded (the one whose ``MjModel`` pointers we pass)."""
    here = Path(mujoco.__file__).parent
    found = sorted(here.glob("libmujoco.so*")) or sorted(here.glob("libmujoco*.dylib"))
    if not found:
        raise OSError(f"no libmujoco in {here}")
    return found[0]


def build() -> Path:
    """Compile ``_branches.c`` (once per source and MuJoCo version); the shared library's path."""
    lib = _libmujoco()
    source = SOURCE.read_bytes()
    tag = hashlib.sha1(source + mujoco.__version__.encode() + str(lib).encode()).hexdigest()[:12]
    out = cache_dir() / f"xneuron-branches-{mujoco.__version__}-{tag}.so"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(f".{os.getpid()}.tmp")
    command = [
        os.environ.get("CC", "cc"), "-O2", "-shared", "-fPIC", f"-I{lib.parent / 'include'}", str(SOURCE),
        "-o", str(tmp), f"-L{lib.parent}", f"-l:{lib.name}", f"-Wl,-rpath,{lib.parent}",
    ]  # fmt: skip
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=120, check=False)
    except (OSError, subprocess.TimeoutExpired) as error:
        raise OSError(f"cannot run {command[0]} ({error.__class__.__name__}); install a C compiler or set CC for the C step") from None
    if done.returncode != 0:
        tmp.unlink(missing_ok=True)
        raise OSError(f"{command[0]} failed: {(done.stderr or done.stdout).strip().splitlines()[-1:]}")
    os.replace(tmp, out)  # atomic: processes building at once each write their own tmp
    return out


def libraries() -> tuple[ctypes.CDLL, ctypes.CDLL] | str:
    """``(libmujoco, branches)`` loaded, or why the C path is not used (also ``XNEURON_BRANCHES=python``)."""
    if os.environ.get("XNEURON_BRANCHES", "c") == "python":
        return "XNEURON_BRANCHES=python"
    return _load()


@functools.cache
def _load() -> tuple[ctypes.CDLL, ctypes.CDLL] | str:
    try:
        libmj = ctypes.CDLL(str(_libmujoco()))
        if not hasattr(libmj, "mjb_apply"):
            return f"MuJoCo {mujoco.__version__} has no batch API (mjb_apply, MuJoCo >= 4)"
        branches = ctypes.CDLL(str(build()))
    except OSError as error:
        return str(error)
    libmj.mjb_makeBatch.restype = _P
    libmj.mjb_makeBatch.argtypes = [_P, ctypes.c_int, ctypes.POINTER(_Config), ctypes.c_char_p, ctypes.c_int]
    libmj.mjb_state.restype = ctypes.POINTER(ctypes.c_double)
    libmj.mjb_state.argtypes = [_P]
    libmj.mjb_nstate.argtypes = [_P]
    libmj.mjb_deleteBatch.argtypes = [_P]
    libmj.mjb_setModels.argtypes = [_P, _P]
    libmj.mjb_error.restype = ctypes.c_char_p
    libmj.mjb_error.argtypes = [_P, ctypes.c_int]
    branches.xn_step.argtypes = [_P, _P, ctypes.c_int, ctypes.POINTER(_Step)]
    return libmj, branches


def field_offsets(model: mujoco.MjModel, fields: list[str]) -> np.ndarray | None:
    """Each field's byte offset from ``qpos`` in an ``MjData`` of ``model``, or None if it is not one fixed
    array in the data's buffer (checked on two allocations: the C side finds a field by its offset)."""
    offsets = []
    for d in (mujoco.MjData(model), mujoco.MjData(model)):
        row = []
        for name in fields:
            value = getattr(d, name, None)
            if not isinstance(value, np.ndarray) or value.dtype != np.float64:
                return None
            row.append(value.ctypes.data - d.qpos.ctypes.data)
        offsets.append(row)
    return np.array(offsets[0], np.int64) if offsets[0] == offsets[1] else None


class BranchBatch:
    """``nsim`` branch states of one model, stepped in C by the calling thread, and their outputs.

    ``offsets`` are ``field_offsets(model, fields)``. Load states into ``state`` (nsim, nstate),
    ``step(k, actions)`` advances the first ``k``; then ``rows[i]`` holds branch i's copied-out ``fields``
    (an object ``_get_obs`` reads as its ``data``) and ``velocity``/``quat``/``height``/``qpos`` its
    measured kinematics. One batch per thread: MuJoCo
    serializes the calls on one batch.
    """

    def __init__(
        self, model, nsim: int, fields: list[str], offsets: np.ndarray, frame_skip: int, root: int, qpos_adr: np.ndarray
    ) -> None:
        loaded = libraries()
        if isinstance(loaded, str):
            raise OSError(loaded)
        self._mj, self._lib = loaded
        error = ctypes.create_string_buffer(500)
        self._b = self._mj.mjb_makeBatch(model._address, nsim, ctypes.byref(_Config(1, 0)), error, 500)
        if not self._b:
            raise OSError(error.value.decode())
        # step on the env's own model, not the batch's copy of it: an env that edits its model (domain
        # randomisation) is then stepped as the thread path steps it
        self._models = (_P * nsim)(*[model._address] * nsim)
        self._mj.mjb_setModels(self._b, self._models)
        self._model = model
        self.nsim = nsim
        self.state = np.ctypeslib.as_array(self._mj.mjb_state(self._b), shape=(nsim, self._mj.mjb_nstate(self._b)))
        template = mujoco.MjData(model)
        outs = {f: np.zeros((nsim, *getattr(template, f).shape)) for f in fields}
        self.rows = [types.SimpleNamespace(**{f: outs[f][i] for f in fields}) for i in range(nsim)]
        self.ctrl = np.zeros((nsim, model.nu))
        self.velocity, self.quat = np.zeros((nsim, 6)), np.zeros((nsim, 4))
        self.height, self.qpos = np.zeros(nsim), np.zeros((nsim, len(qpos_adr)))
        self._ids = np.arange(nsim, dtype=np.int32)
        # everything the C side reads or writes, kept alive as long as the batch
        size = np.array([outs[f][0].nbytes for f in fields], np.int64)
        out = (_P * max(len(fields), 1))(*[outs[f].ctypes.data for f in fields])
        adr, offsets = np.asarray(qpos_adr, np.int32), np.asarray(offsets, np.int64)
        self._keep = (outs, offsets, size, out, adr)
        self._arg = _Step(
            self.ctrl.ctypes.data, frame_skip, len(fields), offsets.ctypes.data, size.ctypes.data,
            ctypes.cast(out, _P), root, len(adr), adr.ctypes.data, self.velocity.ctypes.data,
            self.quat.ctypes.data, self.height.ctypes.data, self.qpos.ctypes.data,
        )  # fmt: skip

    def step(self, k: int, actions: np.ndarray) -> None:
        """Advance branches 0..k-1 with ``actions`` (k rows): one C call, the GIL released throughout."""
        self.ctrl[:k] = actions
        failed = self._lib.xn_step(self._b, self._ids.ctypes.data, k, ctypes.byref(self._arg))
        if failed:
            bad = next(i for i in range(k) if self._mj.mjb_error(self._b, i))
            raise RuntimeError(f"MuJoCo failed in {failed} branches ({self._mj.mjb_error(self._b, bad).decode()})")

    def __del__(self) -> None:
        if getattr(self, "_b", None):
            self._mj.mjb_deleteBatch(self._b)
            self._b = None
