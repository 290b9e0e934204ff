"""Every config and file format xneuron reads, as pydantic models: one place that says what is valid.

A step's config is what decides its result; the store keeps it and compares it on every rerun.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from xneuron_cli.errors import XNeuronError


class _Config(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RolloutConfig(_Config):
    env: str
    env_kwargs: dict[str, Any] = {}
    policy_fingerprint: str
    episodes: int = Field(gt=0)
    steps: int = Field(gt=1)
    seed: int = Field(default=0, ge=0)


class InterveneConfig(_Config):
    magnitude: float | None = Field(default=None, description="intervention i; None: 10 x mean |activation|")
    window: int = Field(default=1, ge=0)
    repeats: int = Field(default=4, gt=0)
    seed: int = Field(default=0, ge=0)
    normalize: Literal["none", "std"] = Field(default="none", description="std: attributes in rollout std units")


class LocateConfig(_Config):
    target: dict[str, float]
    alpha: float | None = Field(default=None, description="minimum I_n; None: 0.02 x max I_n")
    beta: float = Field(default=0.1, ge=0, le=1)
    top: int = Field(default=10, gt=0)
    signed: bool = False
    neurons: int = Field(default=1, ge=1, le=4)


class EditConfig(_Config):
    target: dict[str, float] | None
    neuron: str
    value: float | None = None
    start: int = Field(ge=0)
    duration: int = Field(gt=0)
    episodes: int = Field(gt=0)
    max_iterations: int = Field(default=12, gt=0)
    tolerance: float = Field(default=0.1, gt=0)


class Target(_Config):
    """A target file: the desired change of attributes, e.g. ``examples/targets/turn_left.yaml``."""

    name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$")
    env: str | None = None
    description: str | None = None
    delta: dict[str, float] = Field(min_length=1)


def one_line(exc: ValidationError) -> str:
    """The first pydantic error as ``field: message``."""
    err = exc.errors()[0]
    where = ".".join(str(p) for p in err["loc"]) or "value"
    return f"{where}: {err['msg']}"


def read_yaml(path: Path, what: str, hint: str) -> object:
    """A YAML file's content, with one-line errors for a missing or malformed file (every YAML xneuron reads)."""
    if not path.is_file():
        raise XNeuronError(f"{what} {path} does not exist; {hint}")
    try:
        return yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark else ""
        raise XNeuronError(f"{path} is malformed YAML{where}: {getattr(exc, 'problem', exc)}; fix the file") from None


def load_target(path: str | Path) -> Target:
    """Read and validate a target YAML file, with one-line errors for every way it can be wrong."""
    path = Path(path)
    raw = read_yaml(path, "target file", "see examples/targets/ for the format")
    if not isinstance(raw, dict):
        raise XNeuronError(f"{path} must be a YAML mapping with name and delta; see examples/targets/")
    try:
        return Target(**raw)
    except ValidationError as exc:
        raise XNeuronError(f"{path}: {one_line(exc)}") from None
    except TypeError as exc:
        raise XNeuronError(f"{path}: {exc}") from None


def parse_env_kwargs(text: str | None) -> dict[str, Any]:
    """``--env-kwargs`` JSON as a dict."""
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise XNeuronError(f"--env-kwargs is not valid JSON ({exc.msg} at character {exc.pos}); e.g. '{{\"density\": 2}}'") from None
    if not isinstance(value, dict):
        raise XNeuronError("--env-kwargs must be a JSON object, e.g. '{\"density\": 2}'")
    return value


def validated(model: type[_Config], **values: Any) -> Any:
    """Build a config, turning a validation error into a one-line message naming the flag."""
    try:
        return model(**values)
    except ValidationError as exc:
        err = exc.errors()[0]
        flag = "--" + str(err["loc"][0]).replace("_", "-") if err["loc"] else "value"
        raise XNeuronError(f"{flag}: {err['msg']}") from None
