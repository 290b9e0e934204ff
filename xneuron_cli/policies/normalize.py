"""Observation normalisation saved beside a policy: stable-baselines3's ``VecNormalize`` statistics, as rl-zoo3 saves
them (``vecnormalize.pkl``), read without running the pickle's code.

Why: most rl-zoo3 MuJoCo agents were trained under ``VecNormalize``; their networks expect observations normalised
by the running statistics saved beside the model, and fed raw ones they act on inputs off by orders of magnitude,
silently. ``VecNormalize.save`` pickles the whole wrapper, so loading it with ``pickle`` could run any code the file
names. :func:`read_vecnormalize` unpickles it with a reader that builds numpy arrays and scalars only; every other
object the file names (the wrapper, its ``RunningMeanStd``, gymnasium spaces, numpy's random generators) becomes an
inert record of its state, and anything else is refused.
"""

from __future__ import annotations

import hashlib
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from xneuron_cli.errors import XNeuronError
from xneuron_cli.policies.trust import untrusted

#: What rl-zoo3 and SB3 name the statistics file.
VECNORMALIZE = "vecnormalize.pkl"
#: numpy's constructors of arrays, dtypes and scalars: the only calls the reader makes.
_BUILDERS = {
    ("numpy._core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "_reconstruct"), ("numpy", "ndarray"),
    ("numpy", "dtype"), ("numpy._core.multiarray", "scalar"), ("numpy.core.multiarray", "scalar"),
}  # fmt: skip
#: Objects the file may hold, kept as inert records of their state (never constructed).
_RECORDED = ("stable_baselines3.", "sb3_contrib.", "gymnasium.spaces.", "numpy.random.")


@dataclass(frozen=True)
class ObservationNormalizer:
    """``VecNormalize``'s observation transform in evaluation: ``clip((obs - mean) / sqrt(var + epsilon), -clip, clip)``
    in float64, then float32, the expression and order SB3 uses (so the result is its, bit for bit, for the same
    input). ``source`` is the file it was read from."""

    mean: np.ndarray
    var: np.ndarray
    epsilon: float
    clip: float
    source: str = ""

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, np.float64)
        return np.clip((x - self.mean) / np.sqrt(self.var + self.epsilon), -self.clip, self.clip).astype(np.float32)

    @property
    def size(self) -> int:
        return int(self.mean.shape[0])

    def fingerprint_bytes(self) -> bytes:
        """The statistics as bytes, for the policy's fingerprint (the same statistics, the same policy)."""
        return b"".join([self.mean.astype(np.float64).tobytes(), self.var.astype(np.float64).tobytes(),
                         np.float64(self.epsilon).tobytes(), np.float64(self.clip).tobytes()])  # fmt: skip

    def describe(self) -> dict:
        return {"file": self.source, "size": self.size, "clip": self.clip, "epsilon": self.epsilon,
                "sha256": hashlib.sha256(self.fingerprint_bytes()).hexdigest()}  # fmt: skip


class _Record:
    """An object of the file kept as its pickled state, never constructed."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args, self.state = args, None

    def __setstate__(self, state: Any) -> None:
        self.state = state


class _Refused(Exception):
    pass


class _Reader(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _BUILDERS:
            return super().find_class(module, name)
        if module.startswith(_RECORDED):
            return type(name, (_Record,), {})
        raise _Refused(f"{module}.{name}")


def _state(value: Any, path: Path) -> dict:
    state = value.state if isinstance(value, _Record) else None
    if isinstance(state, tuple) and state and isinstance(state[0], dict):
        state = state[0]
    if not isinstance(state, dict):
        raise XNeuronError(f"{path} holds no VecNormalize statistics; pass the vecnormalize.pkl that VecNormalize.save wrote")
    return state


def read_vecnormalize(path: str | Path, trust: bool = False) -> ObservationNormalizer | None:
    """The observation statistics of a ``VecNormalize.save`` file, or None if it normalised rewards only.

    Read by a restricted unpickler (module docstring); a file that names anything else is refused in one line naming
    ``--trust-policy-code``, which reads it with SB3's own ``VecNormalize.load``-style unpickling instead."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise XNeuronError(f"cannot read {path} ({exc.strerror}); pass an existing vecnormalize.pkl") from None
    try:
        wrapper = pickle.loads(raw) if trust else _Reader(__import__("io").BytesIO(raw)).load()
    except _Refused as exc:
        raise untrusted(path, f"it names {exc}, which is no part of VecNormalize's statistics") from None
    except Exception as exc:  # noqa: BLE001 -- a file that does not unpickle at all is no statistics file
        raise XNeuronError(f"{path} is not a VecNormalize statistics file ({type(exc).__name__}); pass the vecnormalize.pkl VecNormalize.save wrote") from None
    state = wrapper.__dict__ if trust else _state(wrapper, path)
    if not state.get("norm_obs", True):
        return None
    if state.get("norm_obs_keys"):
        raise XNeuronError(f"{path} normalises a dict observation ({state['norm_obs_keys']}); xneuron needs a flat Box observation")
    rms = state.get("obs_rms")
    stats = rms.__dict__ if trust else _state(rms, path)
    mean, var = (np.asarray(stats.get(k), np.float64) for k in ("mean", "var"))
    if mean.ndim != 1 or var.shape != mean.shape or not np.all(np.isfinite(mean)) or not np.all(var >= 0):
        raise XNeuronError(f"{path}: its observation statistics are not a mean and variance per observation; save them with VecNormalize.save")
    return ObservationNormalizer(mean, var, float(state.get("epsilon", 1e-8)), float(state.get("clip_obs", 10.0)), str(path.resolve()))


def beside(policy: Path) -> Path | None:
    """The statistics rl-zoo3 or a user saved with a model file: ``vecnormalize.pkl`` next to it, or in the folder rl-zoo3
    names after the env (``Hopper-v3.zip`` + ``Hopper-v3/vecnormalize.pkl``)."""
    for candidate in (policy.with_name(VECNORMALIZE), policy.parent / policy.stem / VECNORMALIZE):
        if candidate.is_file():
            return candidate
    return None


def model_in_folder(folder: Path) -> Path:
    """The model of an rl-zoo3 folder (``logs/<algo>/<env>_<n>/`` or ``rl-trained-agents/<algo>/<env>_<n>/``): the zip
    named after the env, else ``best_model.zip``, else its only zip."""
    zips = sorted(p for p in folder.glob("*.zip") if p.is_file())
    named = [p for p in zips if folder.name.startswith(p.stem)]
    for choice in (named, [p for p in zips if p.name == "best_model.zip"], zips if len(zips) == 1 else []):
        if choice:
            return choice[0]
    listed = ", ".join(p.name for p in zips) or "none"
    raise XNeuronError(f"{folder} holds no single model zip (found: {listed}); pass the .zip itself")


def statistics_in_folder(folder: Path, model: Path) -> Path | None:
    """An rl-zoo3 folder's statistics: beside the model, or in the env-named subfolder (``<env>/vecnormalize.pkl``)."""
    found = beside(model)
    if found is not None:
        return found
    nested = sorted(folder.glob(f"*/{VECNORMALIZE}"))
    return nested[0] if len(nested) == 1 else None
