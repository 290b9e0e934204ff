"""Every config and file format xneuron reads, as pydantic models: one place that says what is valid.

A step's config is what decides its result; the store keeps it and compares it on every rerun.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator, model_validator
from pydantic.fields import FieldInfo

from xneuron_cli.errors import XNeuronError, setting

ModelT = TypeVar("ModelT", bound=BaseModel)


class _Config(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RolloutConfig(_Config):
    """``rollout``: S episodes of T steps of ``env``, seeded. The policy is given beside it: the store keeps its
    weights' fingerprint in the stored config (:meth:`stored`), so a moved file with the same weights still fits."""

    env: str = Field(description="the env: metadrive-like or gym:<ID>, e.g. gym:Walker2d-v5")
    env_kwargs: dict[str, Any] = Field(default={}, description="JSON kwargs for the env, e.g. '{\"density\": 1}'")
    episodes: int = Field(default=4, gt=0, description="S: episodes to record")
    steps: int = Field(default=200, gt=1, description="T: steps per episode")
    seed: int = Field(default=0, ge=0, description="seed of the episodes")

    def stored(self, policy_fingerprint: str) -> dict[str, Any]:
        """The config the rollout group keeps: this one with the policy's fingerprint."""
        return {"env": self.env, "env_kwargs": dict(self.env_kwargs), "policy_fingerprint": policy_fingerprint,
                "episodes": self.episodes, "steps": self.steps, "seed": self.seed}  # fmt: skip


def _targets_by_name(value: Any) -> Any:
    """A list of targets (Target objects, files or bundled names) as {name: delta}, for a config that keeps targets:
    its key keeps what each asks, not where it was read from."""
    if isinstance(value, (list, tuple)):
        return {t.name: dict(t.delta) for t in map(as_target, value)}
    return value


class InterveneConfig(_Config):
    magnitude: float | None = Field(default=None, description="intervention i (default: 10 x mean |activation|)")
    window: int = Field(default=1, ge=0, description="w: steps after t0 summed into the effect")
    repeats: int = Field(default=4, gt=0, description="R: moments t0 per episode")
    seed: int = Field(default=0, ge=0, description="seed of the moments t0")
    normalize: Literal["none", "std"] = Field(
        default="none", description="attribute units for Eq. 1: none (raw) or std (each attribute's rollout std)"
    )
    screen: int | None = Field(default=None, gt=0, description="K: estimate every neuron's effect first (exact action "
                               "change, linearised physics; docs/method.md), then branch only the K it ranks highest")  # fmt: skip
    screen_per_direction: int = Field(default=4, ge=0, description="with a screen: also branch, for each attribute and "
                                      "sign, the this-many neurons it ranks first for changing that attribute alone")  # fmt: skip
    screen_check: int = Field(default=32, ge=0, description="with a screen: this many other neurons, drawn at random, "
                              "branched too, to measure what the screen missed")  # fmt: skip
    screen_targets: dict[str, dict[str, float]] = Field(default={}, description="with a screen: targets (files or bundled "
                                                        "names) to be located later, whose first candidates by the "
                                                        "screen are branched too")  # fmt: skip
    screen_per_target: int = Field(default=16, ge=0, description="with screen targets: the candidates kept for each")
    units: Literal["neurons", "features", "directions"] = Field(default="neurons", description="what to intervene on: the "
                                                                "neurons, the store's sparse-autoencoder features (the "
                                                                "features step) or its directions (the directions step)")  # fmt: skip

    _resolve_targets = field_validator("screen_targets", mode="before")(_targets_by_name)

    def stored(self) -> dict[str, Any]:
        """The config the intervene group keeps: the screen's settings only when it screens, its targets only when it
        has some, the units only when they are not the neurons (so stores made before these existed, or without
        them, keep their key)."""
        targets = {"screen_targets", "screen_per_target"}
        exclude = (set() if self.screen_targets else targets) if self.screen else {"screen", "screen_per_direction", "screen_check", *targets}
        return self.model_dump(exclude=exclude | ({"units"} if self.units == "neurons" else set()))


class FeaturesConfig(_Config):
    """``features``: a top-k sparse autoencoder per layer, trained on the rollout's activations (method/features.py)."""

    layers: list[int] | None = Field(default=None, description="layers to train a dictionary for (default: each)")
    expansion: int = Field(default=4, gt=0, description="features per neuron of the layer (the dictionary's size)")
    k: int = Field(default=8, gt=0, description="features active per step (top-k)")
    epochs: int = Field(default=200, gt=0, description="passes over the recorded steps")
    batch: int = Field(default=256, gt=0, description="steps per Adam step")
    lr: float = Field(default=1e-3, gt=0, description="Adam's learning rate")
    seed: int = Field(default=0, ge=0, description="seed of the initial dictionary and the batches")


class DirectionsConfig(_Config):
    """``directions``: units that are neither neurons nor learned features (method/directions.py): steering vectors,
    one per target and layer (the mean activation where the target's attributes run high minus where they run low),
    or random directions of a given norm (their control)."""

    kind: Literal["steering", "random"] = Field(description="steering vectors for the targets, or random directions")
    targets: dict[str, dict[str, float]] = Field(default={}, description="steering: the targets (files or bundled names)")
    layers: list[int] | None = Field(default=None, description="layers to make directions in (default: each)")
    share: float = Field(default=0.25, gt=0, le=0.5, description="steering: the share of recorded steps counted high, and low")
    count: int = Field(default=64, gt=0, description="random: directions per layer")
    norm: float = Field(default=1.0, gt=0, description="random: each direction's norm (1: a neuron's)")
    seed: int = Field(default=0, ge=0, description="random: seed of the directions")

    _resolve_targets = field_validator("targets", mode="before")(_targets_by_name)

    @model_validator(mode="after")
    def _steering_has_targets(self) -> DirectionsConfig:
        if self.kind == "steering" and not self.targets:
            raise ValueError("steering directions need at least one target")
        return self


class LocateConfig(_Config):
    """``locate``: the Eq. 5 thresholds, how many candidates to return, and the matching options. The target is
    given beside it (the stored config keeps its ``delta``)."""

    alpha: float | None = Field(default=None, description="minimum Impact Factor (default: 0.02 x max I_n)")
    beta: float = Field(default=0.1, ge=0, le=1, description="minimum Preference Factor")
    top: int = Field(default=10, gt=0, description="candidates returned and shown (the whole ranking is stored)")
    signed: bool = Field(default=False, description="also match the negated target (edited with a negative value)")
    neurons: int = Field(default=1, ge=1, le=4, description="also find a set of up to K (<= 4) neurons edited together")
    twins: bool = Field(default=False, description="a mirror-equivariant policy: alternate the ranking with the twins of "
                        "the neurons ranked for the target's mirror image")  # fmt: skip

    def stored(self, target: Target) -> dict[str, Any]:
        """The config the locate group keeps (``top`` only trims what is returned)."""
        return {"target": dict(target.delta), **self.model_dump(exclude={"top"})}


PositiveInt = Annotated[int, Field(gt=0)]
NonNegativeInt = Annotated[int, Field(ge=0)]


#: Steps an edit stays on when ``duration`` is not given (at most to the episodes' end).
EDIT_DURATION = 10
#: Tuning episodes when ``episodes`` is not given: up to this many of the recorded ones (a 10-step edit's effect on
#: a walker varies a lot from one episode to the next: measured per-episode shares of -0.5 to 3.3 around a mean of
#: 1 on ant-forward's turn).
EDIT_EPISODES = 8


def edit_timing(start: int | None, duration: int | str | None, episodes: int | None, steps: int, recorded: int) -> tuple[int, int, int]:
    """An edit's ``start`` (default T/4), ``duration`` (default 10, at most to the end; ``end``: to the end) and tuning
    ``episodes`` (default up to 8 of the ``recorded``) as numbers, for ``steps``-step episodes: ``edit``'s rule and
    the suites'."""
    start = steps // 4 if start is None else start
    duration = steps - start if duration == "end" else min(EDIT_DURATION, steps - start) if duration is None else int(duration)
    return start, duration, min(recorded, EDIT_EPISODES) if episodes is None else episodes


class EditConfig(_Config):
    """``edit``: where the edit is on, how the value is searched, and on what it is judged. ``neuron`` and ``value``
    given: that edit is applied as is; else the located candidates are searched. ``start``, ``duration`` and
    ``episodes`` left None are resolved against the rollout (:meth:`resolved`)."""

    neuron: str | None = Field(default=None, description="edit this neuron (L:i) instead of the located ones")
    value: float | None = Field(default=None, description="apply this edit value as is (no search)")
    start: int | None = Field(default=None, ge=0, description="step the edit starts at (default: T/4)")
    duration: PositiveInt | Literal["end"] | None = Field(
        default=None, description="steps the edit stays on (default: 10), or 'end': to the episodes' end"
    )
    episodes: PositiveInt | None = Field(default=None, description="tuning episodes (default: up to 8 of the rollout's)")
    max_iterations: int = Field(default=8, gt=0, description="search rounds per candidate (the batched grid is the first)")
    tolerance: float = Field(default=0.1, gt=0, description="reached when the achieved share of the target is within this of 1")
    bound: float | None = Field(default=None, gt=0, description="largest |e| searched (default: 10 x max(i, q99 |h_n|))")
    allow_flip: bool = Field(default=False, description="also search the sign opposite to the located one")
    candidates: int = Field(default=3, gt=0, description="located candidates to try down the ranking until one reaches the target")
    heldout: int = Field(default=4, ge=0, description="fresh episodes (not used to tune) the value is judged on")
    estimator: Literal["paper", "projected"] = Field(
        default="paper", description="estimate put in the grid: paper (i|Δ|/I_n) or projected (i|Δ|²/<I_n,Δ>)"
    )

    def stored(self, target: Target | None) -> dict[str, Any]:
        """The config the edit group keeps (resolved first: every value is a number)."""
        values = self.model_dump()
        return {"target": dict(target.delta) if target else None, **values, "neuron": self.neuron or "located"}


class DissectConfig(_Config):
    """``dissect``: the STFT window of xneuron's reading, or ``faithful``: as metadriverse/policydissect computes it."""

    window: int = Field(default=32, ge=4, description="STFT window (steps)")
    faithful: bool = Field(default=False, description="as metadriverse/policydissect computes it (docs/method.md)")


class InterpretView(_Config):
    """What ``interpret`` shows (its result has no settings)."""

    top: int = Field(default=10, gt=0, description="rows to show, and radar charts to plot")


class ReportView(_Config):
    """Where ``report`` writes and how many neurons it charts."""

    out: Path = Field(default=Path("report.html"), description="the HTML file to write")
    top: int = Field(default=8, gt=0, description="radar charts of this many neurons by Impact Factor")


class TrainConfig(_Config):
    """How ``train`` runs besides its env, algorithm, length and output (``training.locomotion.train``)."""

    seed: int = Field(default=0, ge=0, description="seed: the same seed and settings give the same weights")
    eval_every: int = Field(default=10_000, gt=0, description="evaluate (deterministic action, fixed seeds) every N steps")
    eval_episodes: int = Field(default=5, gt=0, description="episodes per periodic evaluation (seeds 1000, 1001, ...)")
    checkpoint_every: int = Field(default=50_000, ge=0, description="save the full checkpoint every N steps (0: only at the end)")
    mirror: bool = Field(default=False, description="SAC: a mirror-equivariant actor (twin neurons), trained on mirrored transitions too")
    mirror_buffer: bool = Field(default=False, description="SAC: a plain actor trained on each transition and its mirror (symmetry by training)")
    width: int = Field(default=256, ge=2, description="units in each of the actor's two hidden layers (the critics stay 2x256)")


class PlayConfig(_Config):
    """How ``play`` runs its episodes."""

    seed: int = Field(default=0, ge=0, description="seed: episode e is reset like rollout's episode e")
    steps: int = Field(default=800, ge=1, description="T: steps per episode (then the next one starts)")


class EvaluateRun(_Config):
    """How ``evaluate`` spreads its suites."""

    jobs: int = Field(default=1, ge=1, description="suites run at once, each in its own process (2 on 2 cores: less wall time, the same tables)")


def default(model: type[BaseModel], name: str) -> Any:
    """The default of a config model's field: the one place it is written, which functions and flags read."""
    return model.model_fields[name].default


def like(model: type[BaseModel], name: str, **override: Any) -> Any:
    """A field that is ``model``'s field ``name`` (its default, bounds and description) changed only by ``override``,
    written beside it: how a suite restates a step's setting without writing its default a second time."""
    return FieldInfo.merge_field_infos(model.model_fields[name], Field(**override))


class Criterion(_Config):
    """One test of an edited episode against its unedited twin, on one attribute (docs/evaluate.md).

    ``change`` is edited minus unedited at the same step. Exactly one of the four tests is given:
    ``reach``: the change reaches this value (in its sign's direction) at some judged step;
    ``mean``: the mean change over the judged steps is at least this (in its sign's direction);
    ``keep_ratio``: the edited value stays at least this fraction of the unedited one at every step;
    ``keep_within``: |change| stays at most this at every step.
    """

    attribute: str
    reach: float | None = None
    mean: float | None = None
    keep_ratio: float | None = Field(default=None, ge=0)
    keep_within: float | None = Field(default=None, ge=0)

    @model_validator(mode="after")
    def _one_test(self) -> Criterion:
        given = [k for k in CRITERION_TESTS if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(f"criterion on {self.attribute} needs exactly one of {', '.join(CRITERION_TESTS)}, got {len(given) or 'none'}")
        if given[0] in ("reach", "mean") and getattr(self, given[0]) == 0:
            raise ValueError(f"criterion on {self.attribute}: {given[0]} must be non-zero (its sign is the direction)")
        return self

    @property
    def test(self) -> tuple[str, float]:
        return next((k, float(getattr(self, k))) for k in CRITERION_TESTS if getattr(self, k) is not None)


CRITERION_TESTS = ("reach", "mean", "keep_ratio", "keep_within")


class Success(_Config):
    """How a target's behaviour is judged: an edited episode passes when every criterion holds over the
    first ``steps`` steps from the edit's start and (with ``no_failure``) the agent neither crashes nor falls
    there; an edit evokes the behaviour when at least ``episodes_share`` of its evaluation episodes pass."""

    steps: int | None = Field(default=None, gt=0, description="judged steps from the edit's start; None: the edit's duration")
    criteria: list[Criterion] = Field(min_length=1)
    no_failure: bool = True
    episodes_share: float = Field(default=0.75, gt=0, le=1)


class Target(_Config):
    """A target file: the desired change of attributes, e.g. ``examples/targets/turn_left.yaml``, and
    optionally how success at the behaviour is judged (``success``, used by ``xneuron evaluate``)."""

    name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$")
    env: str | None = None
    description: str | None = None
    delta: dict[str, float] = Field(min_length=1)
    success: Success | None = None


class SuiteRollout(_Config):
    """A suite's rollouts: ``rollout``'s settings of the same names, and the seeds (one run store each)."""

    episodes: int = like(RolloutConfig, "episodes")
    steps: int = like(RolloutConfig, "steps")
    seed: int = like(RolloutConfig, "seed")
    seeds: list[int] | None = Field(default=None, min_length=1, description="rollout seeds (one run store each); None: [seed]")

    @property
    def all_seeds(self) -> list[int]:
        return list(self.seeds) if self.seeds else [self.seed]


class SuiteEdit(_Config):
    """Where and how long each candidate is edited, on how many recorded episodes it is tuned, with what search
    budget (rounds: the batched grid is one), and on how many fresh episodes it is judged: ``edit``'s settings of the
    same names and defaults (``start``, ``duration`` and ``episodes`` resolved against the suite's rollout by
    :func:`edit_timing`). A suite judges every candidate, so it needs held-out episodes, and edits for a number of steps."""

    start: int | None = like(EditConfig, "start")
    duration: PositiveInt | None = like(EditConfig, "duration", description="steps each candidate is edited (default: 10)")
    episodes: PositiveInt | None = like(EditConfig, "episodes")
    max_iterations: int = like(EditConfig, "max_iterations")
    tolerance: float = like(EditConfig, "tolerance")
    heldout: int = like(EditConfig, "heldout", gt=0)
    bound: float | None = like(EditConfig, "bound")


class Method(_Config):
    """A row of the locating table: Policy Dissection (``faithful``: as the original computes it), X-neuron with
    its window and matching options, or random neurons from the Eq. 5 pool (the control)."""

    name: str = Field(min_length=1)
    kind: Literal["xneuron", "dissect", "random"] = "xneuron"
    window: int = Field(default=1, ge=0)
    normalize: Literal["none", "std"] = "none"
    signed: bool = False
    neurons: int = Field(default=1, ge=1, le=4)
    search: Literal["bounded", "secant"] = Field(default="bounded", description="secant: the unbounded search of earlier versions")
    faithful: bool = False
    draws: int = Field(default=3, gt=0, description="random: draws of `top` neurons")
    random_seed: int = Field(default=0, ge=0)
    seeds: Literal["all", "first"] = Field(default="all", description="the suite's rollout seeds this row runs on")
    screen: PositiveInt | None = Field(default=None, description="X-neuron: intervene with a screen of K, aimed at the "
                                       "suite's behaviours (its own run store)")  # fmt: skip
    units: Literal["neurons", "features", "steering", "random"] = Field(
        default="neurons", description="what the row edits (docs/method.md, 'Units'): X-neuron on neurons, features "
        "(X-feature) or the behaviour's own steering vectors; random on neurons or random directions")  # fmt: skip
    twins: bool = Field(default=False, description="X-neuron on neurons: locate with twins (a mirror-equivariant policy)")

    @model_validator(mode="after")
    def _options_fit_the_kind(self) -> Method:
        if self.screen is not None and (self.kind != "xneuron" or self.units != "neurons"):
            raise ValueError(f"method {self.name!r}: screen is an option of X-neuron rows on neurons")
        if self.twins and (self.kind != "xneuron" or self.units != "neurons" or self.neurons > 1):
            raise ValueError(f"method {self.name!r}: twins is an option of X-neuron rows on single neurons")
        allowed = {"xneuron": ("neurons", "features", "steering"), "random": ("neurons", "random"), "dissect": ("neurons",)}[self.kind]
        if self.units not in allowed:
            raise ValueError(f"method {self.name!r}: a {self.kind} row's units are {' or '.join(allowed)}, not {self.units}")
        return self


class DriveRun(_Config):
    """How ``experiments.shared_control.drive`` runs (Fig. 3): traffic densities (0..6), obstacles per episode,
    episodes per density (the same seeds for every method) and their length."""

    densities: list[int] = Field(default=[0, 1, 2, 3, 4, 5, 6], min_length=1)
    obstacles: int = Field(default=3, ge=0)
    episodes: int = Field(default=3, gt=0)
    seed: int = Field(default=0, ge=0)
    max_steps: int = Field(default=800, gt=0)


#: The default checkpoint course (m), sized from measurement of ant-forward (``experiments.course.course``).
DEFAULT_CHECKPOINTS = ((8.0, 0.0), (14.0, -8.0), (22.0, -8.0))


class CourseRun(_Config):
    """How ``experiments.course.course`` runs (Table I): checkpoints taken in order, each reached within ``radius``
    m; episodes (the same seeds for every method) of at most ``max_steps``; a pulsed turn's ``threshold`` (rad)
    and the ``rest`` steps after it; a sustained turn's longest hold ``max_hold`` (steps; None: unlimited, or in a
    suite's course block with ``tune``, the tuned window) and the step ``command_from`` before which no sustained
    turn is given (None: 0, or with ``tune``, the tuned window's start)."""

    checkpoints: list[tuple[float, float]] = Field(default=list(DEFAULT_CHECKPOINTS))
    episodes: int = Field(default=10, gt=0)
    seed: int = Field(default=0, ge=0)
    max_steps: int = Field(default=1000, gt=0)
    radius: float = Field(default=1.5, gt=0)
    threshold: float = 0.3
    rest: int = Field(default=10, ge=0)
    max_hold: PositiveInt | None = None
    command_from: NonNegativeInt | None = None

    @field_validator("checkpoints", mode="before")
    @classmethod
    def _pairs(cls, checkpoints: Any) -> list[tuple[float, float]]:
        """The checkpoints as float pairs; a one-line error (an XNeuronError, which pydantic passes on) for anything else."""
        try:
            points = [(float(x), float(y)) for x, y in checkpoints]
        except (TypeError, ValueError):
            points = []
        if not points or not all(np.isfinite(points).flat):
            raise XNeuronError(f"checkpoints must be a non-empty list of finite (x, y) pairs in m, got {list(checkpoints)!r}")
        return points


class _Experiment(_Config):
    """The methods a control experiment compares (the original policy first, always) and its commands: command name
    -> the behaviour whose chosen candidate it applies."""

    methods: list[str] = Field(min_length=1)
    commands: dict[str, str] = Field(min_length=1)


class SharedControl(DriveRun, _Experiment):
    """A suite's ``shared_control`` block: the methods driven by the scripted driver, and how the drive runs."""


class CourseTune(_Config):
    """Re-tune each method's course commands as sustained edits on this window of the rollout."""

    start: int = Field(ge=0)
    duration: PositiveInt | Literal["end"] = "end"
    candidates: PositiveInt = Field(default=3, description="candidates each row tries until one reaches: X-neuron down its located ranking, the others down their own (evoked first)")


class CoursePid(_Config):
    """A heading-PID row for ``method`` (Policy Dissection's tracking mode); gains None: the original's."""

    method: str
    kp: float | None = None
    ki: float | None = None
    kd: float | None = None


class Course(CourseRun, _Experiment):
    """A suite's ``course`` block: the methods steered through the course, how it runs, the optional sustained
    re-tuning and PID row, and the method whose first episode is filmed."""

    tune: CourseTune | None = None
    pid: CoursePid | None = None
    video: str | None = None


class Suite(_Config):
    """An evaluation suite file, e.g. ``examples/evaluate/metadrive-like.yaml`` (docs/evaluate.md)."""

    name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$")
    env: str
    env_kwargs: dict[str, Any] = {}
    policy: str
    rollout: SuiteRollout = SuiteRollout()
    repeats: int = Field(default=4, gt=0, description="intervene moments per episode")
    behaviours: list[str] = Field(min_length=1, description="target files with a success block, relative to the suite")
    methods: list[Method] = Field(min_length=1)
    top: int = Field(default=10, gt=0, description="candidates per method and behaviour")
    edit: SuiteEdit = Field(default_factory=SuiteEdit, validate_default=True)
    shared_control: SharedControl | None = Field(default=None, description="the drive experiment (Fig. 3)")
    course: Course | None = Field(default=None, description="the checkpoint course (Table I)")
    features: FeaturesConfig = Field(default_factory=FeaturesConfig, description="the sparse autoencoders of the rows on features")
    paper: dict[str, dict[str, float]] | None = Field(default=None, description="the paper's success rates, by method and behaviour")

    @field_validator("edit")
    @classmethod
    def _edit_timing(cls, edit: SuiteEdit, info: ValidationInfo) -> SuiteEdit:
        """The edit's computed defaults made numbers against this suite's rollout, as ``edit`` makes them."""
        rollout = info.data.get("rollout")
        if rollout is None:  # the rollout block is invalid: its own error says so
            return edit
        start, duration, episodes = edit_timing(edit.start, edit.duration, edit.episodes, rollout.steps, rollout.episodes)
        return edit.model_copy(update={"start": start, "duration": duration, "episodes": episodes})


def one_line(exc: ValidationError) -> str:
    """The first pydantic error as ``field: message``."""
    err = exc.errors()[0]
    where = ".".join(str(p) for p in err["loc"]) or "value"
    return f"{where}: {err['msg'].removeprefix('Value error, ')}"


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


def read_model(path: Path, model: type[ModelT], what: str, hint: str, shape: str, describe: Callable = one_line) -> ModelT:
    """``path``'s YAML validated as ``model``, with one-line errors for a missing, malformed, non-mapping or
    invalid file (``shape`` says what the mapping holds and where to look; ``describe`` words a pydantic error)."""
    raw = read_yaml(path, what, hint)
    if not isinstance(raw, dict):
        raise XNeuronError(f"{path} must be a YAML mapping {shape}")
    try:
        return model(**raw)
    except ValidationError as exc:
        raise XNeuronError(f"{path}: {describe(exc)}") from None
    except TypeError as exc:
        raise XNeuronError(f"{path}: {exc}") from None


#: The example targets that ship with the package (``examples/targets`` in a clone links here).
TARGETS = Path(__file__).with_name("targets")


def bundled_targets() -> list[str]:
    return sorted(p.stem for p in TARGETS.glob("*.yaml"))


def load_target(path: str | Path) -> Target:
    """Read and validate a target YAML file, with one-line errors for every way it can be wrong.

    A name that is not a file (``turn_left`` or ``turn_left.yaml``) is a bundled example target, if one has it.
    """
    path = Path(path)
    if not path.is_file() and path.parent == Path(".") and (TARGETS / f"{path.name.removesuffix('.yaml')}.yaml").is_file():
        path = TARGETS / f"{path.name.removesuffix('.yaml')}.yaml"
    hint = f"see examples/targets/ for the format, or name a bundled target ({', '.join(bundled_targets())})"
    return read_model(path, Target, "target file", hint, "with name and delta; see examples/targets/")


def as_target(target: Target | str | Path | None) -> Target | None:
    """A :class:`Target` as given, or read from a file or a bundled target's name (``"turn_left"``)."""
    return target if target is None or isinstance(target, Target) else load_target(target)


def parse_env_kwargs(text: str | None) -> dict[str, Any]:
    """The env's kwargs given as JSON text (``--env-kwargs``), as a dict."""
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise XNeuronError(f"{setting('env_kwargs')} is not valid JSON ({exc.msg} at character {exc.pos}); e.g. '{{\"density\": 2}}'") from None
    if not isinstance(value, dict):
        raise XNeuronError(f"{setting('env_kwargs')} must be a JSON object, e.g. '{{\"density\": 2}}'")
    return value


def validated(model: type[_Config], **values: Any) -> Any:
    """Build a config, turning a validation error into a one-line message naming the field (the CLI: its flag)."""
    try:
        return model(**values)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = setting(str(err["loc"][0])) if err["loc"] else "value"
        raise XNeuronError(f"{where}: {err['msg']}") from None
