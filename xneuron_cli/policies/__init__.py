"""Policy loading: a bundled name or a file path becomes a hooked :class:`Policy`."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from xneuron_cli.errors import XNeuronError, setting
from xneuron_cli.policies.base import Policy
from xneuron_cli.policies.normalize import beside, model_in_folder, read_vecnormalize, statistics_in_folder
from xneuron_cli.policies.loaders import load_rllib_npz, load_sb3, load_sb3_safe, load_torchscript, trusted, trusting, untrusted  # noqa: F401

DATA = Path(__file__).parent / "data"

#: Bundled policies: name -> (file under policies/data, env it drives, one-line description).
BUNDLED: dict[str, tuple[str, str, str]] = {
    "metadrive-like": (
        "metadrive-like.zip",
        "metadrive-like",
        "PPO 2x128 tanh, trained in light traffic; keeps its lane, never changes lanes on its own",
    ),
    "halfcheetah-forward": (
        "halfcheetah-forward.zip",
        "gym:HalfCheetah-v5",
        "SAC 2x256 tanh, default HalfCheetah-v5 reward: runs forward (make train-halfcheetah)",
    ),
    "walker2d-forward": (
        "walker2d-forward.zip",
        "gym:Walker2d-v5",
        "SAC 2x256 tanh, default Walker2d-v5 reward: walks forward (make train-walker2d)",
    ),
    "ant-forward": (
        "ant-forward.zip",
        "gym:Ant-v5",
        "SAC 2x256 tanh, default Ant-v5 reward (no turning term): walks forward (make train-ant)",
    ),
    "ant-bodyframe": (
        "ant-bodyframe.zip",
        "gym:xneuron/AntBodyFrame-v0",
        "SAC 2x256 tanh; sees only body-frame quantities (no heading), rewarded for walking forward (make train-ant-bodyframe)",
    ),
}


def default_policy(env: str) -> str:
    """The bundled policy of ``env`` (for ``xneuron rollout --env ENV`` without ``--policy``), or a one-line error."""
    names = [name for name, (_, spec, _) in BUNDLED.items() if spec == env]
    if not names:
        have = ", ".join(f"{spec} ({name})" for name, (_, spec, _) in BUNDLED.items())
        raise XNeuronError(f"{env} has no bundled policy; pass {setting('policy', 'FILE')} (bundled: {have})")
    return names[0]


def resolve(spec: str) -> Path:
    """The file behind a bundled name or a path."""
    if spec in BUNDLED:
        return DATA / BUNDLED[spec][0]
    path = Path(spec)
    if not path.exists():
        names = ", ".join(BUNDLED)
        raise XNeuronError(f"policy {spec!r} is neither a bundled policy ({names}) nor an existing file")
    if path.is_dir():
        return model_in_folder(path)  # an rl-zoo3 model folder
    return path


def statistics_for(spec: str, normalizer: str | Path | None = None) -> Path | None:
    """The ``vecnormalize.pkl`` that goes with a policy: ``normalizer`` if given, else the one saved beside the model
    (or in its rl-zoo3 folder); None for a bundled policy or a model saved without one."""
    if normalizer is not None:
        return Path(normalizer)
    if spec in BUNDLED:
        return None
    path = Path(spec)
    if path.is_dir():
        return statistics_in_folder(path, model_in_folder(path))
    return beside(path) if path.suffix == ".zip" else None


def load_policy(spec: str, action_low: np.ndarray, action_high: np.ndarray, trust: bool | None = None,
                activation: str | None = None, normalizer: str | Path | None = None) -> Policy:  # fmt: skip
    """Load ``spec`` (bundled name, SB3 ``.zip``, an rl-zoo3 model folder, TorchScript ``.pt``/``.pth``/``.ts``, or RLlib
    ``.npz``).

    The env's action bounds are needed because npz and TorchScript files do not carry them. Nothing in the
    file runs unless ``trust`` (None: ``XNEURON_TRUST_POLICY_CODE=1``): SB3 zips are read by the safe loader,
    and a file that needs code to open is refused in one line naming ``--trust-policy-code``. Observations are
    normalised by the ``VecNormalize`` statistics saved with the model (``normalizer``, or a ``vecnormalize.pkl``
    beside the zip or in its rl-zoo3 folder), as SB3 does in evaluation; the policy's fingerprint includes them.
    """
    stats = statistics_for(spec, normalizer)
    path = resolve(spec)
    allowed = trusted(trust)
    if path.suffix == ".npz":
        policy = load_rllib_npz(path, action_low, action_high)
    elif zipfile.is_zipfile(path) and is_sb3_zip(path):
        policy = load_sb3(path, action_low, action_high) if allowed else load_sb3_safe(path, action_low, action_high, activation)
    elif path.suffix in (".pt", ".pth", ".ts", ".jit") or zipfile.is_zipfile(path):
        if not allowed:
            raise untrusted(path, "a TorchScript file is a program xneuron would run")
        policy = load_torchscript(path, action_low, action_high)
    else:
        raise XNeuronError(f"{path}: unknown policy format; use an SB3 .zip, a TorchScript .pt, or an RLlib actor .npz")
    if stats is not None:
        policy.normalized(read_vecnormalize(stats, allowed))
    # a bundled name stays a name; a file is recorded by absolute path so workers elsewhere find it
    policy.source = spec if spec in BUNDLED else str(path.resolve())
    return policy


def is_sb3_zip(path: Path) -> bool:
    with zipfile.ZipFile(path) as archive:
        return "data" in archive.namelist() and "policy.pth" in archive.namelist()


def bundled_info() -> list[dict]:
    """What ``xneuron policies`` lists: name, env, description, whether the weights are present."""
    rows = []
    for name, (file, env, description) in BUNDLED.items():
        meta = DATA / Path(file).with_suffix(".json").name
        rows.append(
            {
                "name": name,
                "env": env,
                "description": description,
                "present": (DATA / file).exists(),
                "evaluation": json.loads(meta.read_text()).get("evaluation") if meta.exists() else None,
            }
        )
    return rows
