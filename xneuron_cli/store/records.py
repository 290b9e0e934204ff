"""What each step keeps in its group's attributes, typed: the one place that names the steps and their attributes.

A step group holds its config (``attrs["config"]``, compared on every rerun), whether it is complete, and the
record below; arrays hold everything else (docs/store.md). Readers take a record (``RolloutInfo.read(store)``)
instead of looking attribute names up; writers make one and write its ``attrs()``. Records read stores written
before a field existed (the field then has its old meaning's value).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, TypeVar

import numpy as np

if TYPE_CHECKING:
    import zarr


class Store(Protocol):
    """What a record reads from: a :class:`~xneuron_cli.store.zarr_store.Store` (its complete step groups)."""

    def group(self, step: str) -> zarr.Group: ...

# -- the steps -------------------------------------------------------------------------------------------

ROLLOUT, INTERVENE, INTERPRET, DISSECT = "rollout", "intervene", "interpret", "dissect"
LOCATE, EDIT, FEATURES, DIRECTIONS = "locate", "edit", "features", "directions"
#: The step graph: each step and the one it is made from (its key holds that step's config). ``locate`` and ``edit``
#: are one step per target (``locate/<t>``, ``edit/<t>``), and ``edit/<t>`` is made from ``locate/<t>`` alone.
UPSTREAM: dict[str, str | None] = {ROLLOUT: None, FEATURES: ROLLOUT, DIRECTIONS: ROLLOUT, INTERVENE: ROLLOUT, INTERPRET: INTERVENE, LOCATE: INTERPRET,
                                   EDIT: LOCATE, DISSECT: ROLLOUT}  # fmt: skip
#: Steps with one group per target.
PER_TARGET = (LOCATE, EDIT)
#: What an intervention may work on (``InterveneConfig.units``), and the step that holds each kind's directions
#: (None: the neurons themselves).
UNIT_STEPS: dict[str, str | None] = {"neurons": None, "features": FEATURES, "directions": DIRECTIONS}


def _below(step: str | None) -> list[str]:
    """``step``'s dependents, depth first, children in the order ``UPSTREAM`` declares them."""
    out = []
    for child in (s for s, up in UPSTREAM.items() if up == step):
        out += [child, *_below(child)]
    return out


#: Every step, in the order the steps run (each after the one it is made from).
STEPS = tuple(_below(None))
#: The method's steps in order, rollout to edit (each is made from the one before it; ``features`` and ``directions``,
#: other units than neurons to intervene on, are optional).
PIPELINE = tuple(s for s in STEPS if s not in (DISSECT, FEATURES, DIRECTIONS))


def dependents(step: str) -> list[str]:
    """The steps made from ``step``, directly or not (``locate/<t>`` feeds ``edit/<t>`` only): what replacing it
    makes stale."""
    top = step.split("/")[0]
    if top in PER_TARGET:
        below = [s for s in STEPS if UPSTREAM[s] == top]
        return [f"{s}/{step.split('/', 1)[1]}" for s in below] if "/" in step else below
    return _below(top)


def locate_step(target: str) -> str:
    """The group of a target's ranking."""
    return f"{LOCATE}/{target}"


def edit_step(name: str) -> str:
    """The group of an edit: its target's name, or :func:`manual_name` of a given neuron."""
    return f"{EDIT}/{name}"


def manual_name(neuron: str) -> str:
    """The name of an edit given by neuron and value (``0:3`` -> ``manual-0-3``)."""
    return "manual-" + neuron.replace(":", "-")


# -- JSON ------------------------------------------------------------------------------------------------


def to_jsonable(value: Any) -> Any:
    """numpy scalars and arrays, and records, as plain JSON values, for zarr attributes and ``--json`` output."""
    if isinstance(value, Record):
        return value.to_json()
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


R = TypeVar("R", bound="Record")


class Record:
    """A dataclass record, also readable as the JSON mapping it is stored as (``result["value"]``).

    A step returns its record with ``ran`` set: ``"new"``, ``"resumed"`` or ``"cached"`` (the store held it with this
    config); one read back from a store has ``ran`` None. ``ran`` is not a field: it is how this call went, not what
    the step made, so it is neither stored nor printed by ``--json``."""

    ran: ClassVar[str | None] = None

    @property
    def cached(self) -> bool:
        """Whether the step was a cache hit: the store already held it with this config."""
        return self.ran == "cached"

    def as_ran(self: R, ran: str) -> R:
        """This record, marked with how the step that returns it ran."""
        object.__setattr__(self, "ran", str(ran))
        return self

    def keys(self) -> list[str]:
        return [f.name for f in fields(self)]  # type: ignore[arg-type]

    def __getitem__(self, key: str) -> Any:
        if key not in self.keys():
            raise KeyError(key)
        return getattr(self, key)

    def __contains__(self, key: object) -> bool:
        return key in self.keys()

    def get(self, key: str, default: Any = None) -> Any:
        return getattr(self, key) if key in self.keys() else default

    def to_json(self) -> dict[str, Any]:
        return {k: to_jsonable(getattr(self, k)) for k in self.keys()}


def stored(name: str, kind: type = int) -> property:
    """A record's property that reads setting ``name`` of its stored config (``info.steps``)."""
    return property(lambda self: kind(self.config[name]), doc=f"The stored config's {name}.")


# -- rollout ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RolloutInfo(Record):
    """The rollout: its stored config (env, env_kwargs, policy_fingerprint, episodes, steps, seed), the policy it ran
    (``policy``: a bundled name or an absolute path; ``policy_activation``: the activation given for an SB3 zip that
    does not state it), what the env measures and what the policy's neurons are called."""

    config: dict[str, Any]
    policy: str
    attribute_names: list[str]
    attribute_units: list[str]
    neuron_names: list[str]
    layer_sizes: list[int]
    policy_info: dict[str, Any] = field(default_factory=dict)
    env_info: dict[str, Any] = field(default_factory=dict)
    policy_activation: str | None = None
    mean_abs_activation: float | None = None  # mean |h| over the whole rollout, once it is complete

    @property
    def env(self) -> str:
        return self.config["env"]

    @property
    def env_kwargs(self) -> dict[str, Any]:
        return self.config["env_kwargs"]

    @property
    def policy_fingerprint(self) -> str:
        return self.config["policy_fingerprint"]

    @property
    def policy_normalizer(self) -> str | None:
        """The observation statistics file the rollout's policy used, where it still exists (else the policy's own
        ``vecnormalize.pkl`` is looked for again beside it; the fingerprint says whether it is the same)."""
        from pathlib import Path

        file = (self.policy_info.get("normalizer") or {}).get("file")
        return file if file and Path(file).is_file() else None

    episodes = stored("episodes")
    steps = stored("steps")
    seed = stored("seed")

    @classmethod
    def of(cls, group: zarr.Group) -> RolloutInfo:
        a = group.attrs
        return cls(
            dict(a["config"]), a.get("policy", ""), list(a["attribute_names"]), list(a["attribute_units"]),
            list(a["neuron_names"]), list(a["layer_sizes"]), dict(a.get("policy_info", {})), dict(a.get("env_info", {})),
            a.get("policy_activation"), a.get("mean_abs_activation"),
        )  # fmt: skip

    @classmethod
    def read(cls, store: Store) -> RolloutInfo:
        return cls.of(store.group(ROLLOUT))

    def __repr__(self) -> str:
        return (f"RolloutInfo({self.env!r}, policy={self.policy!r}, {self.episodes}x{self.steps} steps, "
                f"{len(self.neuron_names)} neurons {self.layer_sizes}, {len(self.attribute_names)} attributes)")  # fmt: skip

    def attrs(self) -> dict[str, Any]:
        """What rollout writes when it begins (the config is the store's; the mean when it completes)."""
        return {
            "policy": self.policy, "policy_info": self.policy_info, "env": self.env, "env_info": self.env_info,
            "attribute_names": self.attribute_names, "attribute_units": self.attribute_units,
            "neuron_names": self.neuron_names, "layer_sizes": self.layer_sizes, "policy_activation": self.policy_activation,
        }  # fmt: skip


# -- intervene -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class InterveneInfo(Record):
    """The intervention: its stored config, the magnitude i used (resolved from the default rule), the policy file
    its units opened (the rollout's, or the ``--policy`` of a moved file), whether the branches ran in lockstep
    (either way the same deltas bit for bit) and the episodes long enough for the window."""

    config: dict[str, Any]
    magnitude: float
    policy_path: str
    lockstep: bool = True
    episodes_used: int | None = None
    #: With a screen (``config["screen"]`` = K): the neurons it kept (its top K by I_n and per direction) and the random others checked, both
    #: branched exactly (every other neuron's ``delta`` is NaN), and how good the screen was (``method/screen.quality``).
    screen_kept: list[int] | None = None
    screen_checked: list[int] | None = None
    screen_quality: dict[str, Any] | None = None

    window = stored("window")
    repeats = stored("repeats")
    seed = stored("seed")

    @property
    def branched(self) -> list[int] | None:
        """The neurons branched exactly, sorted; None: all of them (no screen)."""
        if self.screen_kept is None:
            return None
        return sorted([*self.screen_kept, *(self.screen_checked or [])])

    @property
    def normalize(self) -> str:
        return self.config.get("normalize", "none")

    @classmethod
    def of(cls, group: zarr.Group) -> InterveneInfo:
        a = group.attrs
        return cls(dict(a["config"]), float(a["magnitude"]), a.get("policy_path", ""), bool(a.get("lockstep", True)), a.get("episodes_used"),
                   a.get("screen_kept"), a.get("screen_checked"), a.get("screen_quality"))  # fmt: skip

    @classmethod
    def read(cls, store: Store) -> InterveneInfo:
        return cls.of(store.group(INTERVENE))


# -- features --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FeaturesInfo(Record):
    """The sparse autoencoders: their stored config, each layer's quality (``explained_variance``, ``mean_l0``,
    ``dead``, ``features``), the units' names (``fL:k``, live features only) and the rollout's mean |activation| their
    directions are scaled by (``method/features.py``)."""

    config: dict[str, Any]
    layers: dict[str, dict[str, Any]]
    unit_names: list[str]
    mean_abs_activation: float

    @classmethod
    def of(cls, group: zarr.Group) -> FeaturesInfo:
        a = group.attrs
        return cls(dict(a["config"]), dict(a["layers"]), list(a["unit_names"]), float(a["mean_abs_activation"]))

    @classmethod
    def read(cls, store: Store) -> FeaturesInfo:
        return cls.of(store.group(FEATURES))

    def __repr__(self) -> str:
        per = ", ".join(f"layer {k}: EV {v['explained_variance']:.2f}, L0 {v['mean_l0']:.1f}, {v['dead']} dead" for k, v in self.layers.items())
        return f"FeaturesInfo({len(self.unit_names)} units; {per})"


@dataclass(frozen=True)
class DirectionsInfo(Record):
    """Steering vectors or random directions as units: their stored config, the units' names (``sL:<target>`` or
    ``rL:j``) and their norms (``method/directions.py``)."""

    config: dict[str, Any]
    unit_names: list[str]
    norms: list[float]

    @classmethod
    def of(cls, group: zarr.Group) -> DirectionsInfo:
        a = group.attrs
        return cls(dict(a["config"]), list(a["unit_names"]), list(a["norms"]))

    @classmethod
    def read(cls, store: Store) -> DirectionsInfo:
        return cls.of(store.group(DIRECTIONS))


# -- interpret -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class InterpretInfo(Record):
    """The interpretation: its stored config (the intervention's). Its arrays (effect, impact, preference,
    preference_factor, and ``scale``: the attributes' units it divided by) are read labelled by neuron and attribute
    with ``store.dataset("interpret")``."""

    config: dict[str, Any]

    @classmethod
    def of(cls, group: zarr.Group) -> InterpretInfo:
        return cls(dict(group.attrs["config"]))

    @classmethod
    def read(cls, store: Store) -> InterpretInfo:
        return cls.of(store.group(INTERPRET))


# -- locate ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LocatedSet(Record):
    """A set of neurons edited together: flat indices, each one's coefficient c_n = e_n / i (its edit per unit of the
    intervention), and the fit's residual relative to the target."""

    index: list[int]
    coefficient: list[float]
    residual: float

    def members(self, neuron_names: list[str]) -> list[dict[str, Any]]:
        """``{neuron, index, coefficient}`` of each member, as ``locate --json`` prints them."""
        return [{"neuron": neuron_names[n], "index": int(n), "coefficient": c} for n, c in zip(self.index, self.coefficient)]


@dataclass(frozen=True)
class LocateInfo(Record):
    """A target's ranking: the Eq. 5 thresholds used, whether the negated target was matched too, how many neurons
    passed, the target's delta, and the located set (``--neurons K``)."""

    config: dict[str, Any]
    alpha: float
    beta: float
    n_candidates: int
    target_delta: dict[str, float]
    signed: bool = False
    set: LocatedSet | None = None

    @classmethod
    def of(cls, group: zarr.Group) -> LocateInfo:
        a = group.attrs
        located = a.get("set")
        chosen = LocatedSet([int(n) for n in located["index"]], list(located["coefficient"]), float(located["residual"])) if located else None
        return cls(dict(a["config"]), a["alpha"], a["beta"], a["n_candidates"], dict(a["target_delta"]), bool(a.get("signed", False)), chosen)

    @classmethod
    def read(cls, store: Store, target: str) -> LocateInfo:
        return cls.of(store.group(locate_step(target)))

    def attrs(self) -> dict[str, Any]:
        """What locate writes when it completes."""
        extra = {"set": self.set.to_json()} if self.set else {}
        return {"alpha": self.alpha, "beta": self.beta, "signed": self.signed, "n_candidates": self.n_candidates,
                "target_delta": self.target_delta, **extra}  # fmt: skip


@dataclass(frozen=True)
class Ranking(Record):
    """A target's X-neuron candidates, best first, as ``locate`` returns them and ``locate --json`` prints them: each
    ``{neuron, index, distance, impact, preference_factor}`` (and ``sign``, signed), the Eq. 5 thresholds, how many
    neurons passed them, and the located set (``{neurons, relative_residual}``, ``--neurons K``) if one was asked."""

    target: str
    alpha: float
    beta: float
    n_candidates: int
    candidates: list[dict[str, Any]]
    set: dict[str, Any] | None = None

    @property
    def neurons(self) -> list[str]:
        """The candidates' names, best first."""
        return [c["neuron"] for c in self.candidates]

    def to_json(self) -> dict[str, Any]:
        value = super().to_json()
        return value if self.set else {k: v for k, v in value.items() if k != "set"}

    def __repr__(self) -> str:
        return f"Ranking({self.target!r}, {self.n_candidates} candidates, best {self.neurons[:3]})"


# -- edit ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EditResult(Record):
    """What ``edit`` found (or applied), as ``edit --json`` prints it and ``edit/<name>`` keeps it.

    ``edits`` is the edit itself, neuron -> the value added to it while the edit is on: what videos, commands and
    plays apply. For one neuron it is ``{neuron: value}``; for a located set (``neuron`` ``"0:3,1:5"``, ``value``
    the common scale of the members' linear estimates) each member's own value. The rest says how it was found and
    judged: ``status`` (reached, not_reached or applied), the candidate (``rank`` of those ``tried``), its ``sign``
    and ``bound``, the estimates, the search's ``iterations`` (rounds) and ``evaluations``, the ``share`` of the target
    achieved and the changes on the tuning episodes and on fresh held-out ones, and ``context``: the steps before
    and after the edit that ``context_*`` arrays hold."""

    target: str | None
    status: str
    neuron: str
    index: int
    rank: int
    sign: int
    bound: float
    estimate: float | None
    estimator: str
    estimates: dict[str, float]
    value: float
    iterations: int
    evaluations: int
    share: float | None
    target_change: dict[str, float] | None
    achieved_change: dict[str, float]
    steady_change: dict[str, float]
    start: int
    duration: int
    episodes: int
    ended_during_edit: int
    failed_during_edit: int
    heldout_episodes: int
    heldout_seeds: list[int]
    heldout_share: float | None
    heldout_change: dict[str, float] | None
    heldout_steady_change: dict[str, float] | None
    heldout_ended: int | None
    tried: list[dict[str, Any]]
    history: list[dict[str, Any]]
    edits: dict[str, float]
    context: dict[str, int] = field(default_factory=lambda: {"before": 0, "after": 0})
    #: Over the ``context["after"]`` steps after the edit is off (the policy alone again): each attribute's mean change,
    #: and its largest one (signed) of the episodes' mean: the rebound a turn leaves, say.
    after_change: dict[str, float] | None = None
    after_peak: dict[str, float] | None = None

    #: What ``share`` means, in one line (the CLI and the report print it beside it).
    SHARE_MEANING: ClassVar[str] = ("share: the achieved change projected on the asked one, as a fraction of it (100% = the asked "
                                    "change along its direction); what moved across it, the unasked attributes included, is in the table")  # fmt: skip

    @property
    def on_neurons(self) -> bool:
        """Whether the edited unit is a neuron (or a set of them), not a feature or a direction (``fL:k``, ...)."""
        return all(n in self.edits for n in self.neuron.split(","))

    def sentence(self) -> str:
        """What the edit found, in plain words: reached or not, with which neuron, value and share, and held out."""
        window = f"steps {self.start}-{self.start + self.duration - 1}"
        unit = "neuron" if self.on_neurons else "unit"
        edit_text = f"{unit} {self.neuron} += {self.value:.4g}" + (f" (|e| <= {self.bound:.3g})" if self.bound else "")
        if self.status == "applied":
            text = f"applied {edit_text} on {window} of {self.episodes} episodes"
        else:
            shown = f"{self.share:.0%}" if self.share is not None else "-"
            if self.status == "reached":
                text = f"reached the target with {edit_text}: {shown} of the asked change on {window} of {self.episodes} tuning episodes"
            else:
                text = f"could not reach the target: the best edit, {edit_text}, gives {shown} of the asked change on {window}"
            if self.iterations:
                text += f", after {self.iterations} search rounds ({self.evaluations} values)"
            if self.rank > 1 or len(self.tried) > 1:
                text += f"; candidate {self.rank} of {len(self.tried)} tried"
        if self.ended_during_edit:
            text += f"; {self.ended_during_edit} of the {self.episodes} episodes ended during the edit"
        if self.heldout_share is not None:
            text += f". On {self.heldout_episodes} held-out episodes: {self.heldout_share:.0%}, {self.heldout_ended} ended"
        return text + "."

    def __repr__(self) -> str:
        shown = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
        return f"EditResult({self.name!r}, {self.status}, {self.label()}, share {shown(self.share)}, held out {shown(self.heldout_share)})"

    def change_rows(self) -> list[dict[str, Any]]:
        """Every attribute's change, edited minus unedited: asked (0 for one the target does not name: it is asked to
        stay), on the tuning episodes, held out, and after the edit (mean and largest)."""
        rows = []
        for name, achieved in self.achieved_change.items():
            asked = None if self.target_change is None else self.target_change.get(name, 0.0)
            rows.append({
                "attribute": name, "asked": asked, "named": bool(self.target_change) and name in (self.target_change or {})
                and self.target_change[name] != 0.0, "tuning": achieved, "heldout": (self.heldout_change or {}).get(name),
                "after": (self.after_change or {}).get(name), "after_peak": (self.after_peak or {}).get(name),
            })  # fmt: skip
        return rows

    @property
    def name(self) -> str:
        """The edit's name in the store: its target's, or ``manual-L-i`` for a given neuron."""
        return self.target or manual_name(self.neuron)

    @property
    def step(self) -> str:
        return edit_step(self.name)

    def label(self) -> str:
        """The edit in words: ``neuron 0:87 + 7.63``, each member of a set with its own value, or ``unit f0:12 + 1.1``
        (a feature's or a direction's edit, over its layer's neurons)."""
        if len(self.edits) == 1 and self.neuron in self.edits:
            return f"neuron {self.neuron} + {self.value:.3g}"
        if not self.on_neurons:
            return f"unit {self.neuron} + {self.value:.3g}"
        return "neurons " + ", ".join(f"{n} + {v:.3g}" for n, v in self.edits.items())

    def with_context(self, before: int, after: int, after_change: dict[str, float] | None = None,
                     after_peak: dict[str, float] | None = None) -> EditResult:  # fmt: skip
        return replace(self, context={"before": int(before), "after": int(after)}, after_change=after_change, after_peak=after_peak)

    @classmethod
    def from_json(cls, value: dict[str, Any]) -> EditResult:
        """A stored result; one from before ``edits`` existed is the edit of its one neuron."""
        value = dict(value)
        value.setdefault("edits", {value["neuron"]: value["value"]})
        value.setdefault("context", {"before": 0, "after": 0})
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in value.items() if k in known})

    @classmethod
    def of(cls, group: zarr.Group) -> EditResult:
        return cls.from_json(group.attrs["result"])

    @classmethod
    def read(cls, store: Store, name: str) -> EditResult:
        return cls.of(store.group(edit_step(name)))


# -- dissect ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DissectInfo(Record):
    """Policy Dissection's matching: its stored config (window, faithful) and, faithful, the trace each attribute
    was matched by (the attribute, or the observation dimension the original used for it)."""

    config: dict[str, Any]
    traces: list[str] | None = None

    window = stored("window")

    @property
    def faithful(self) -> bool:
        return bool(self.config.get("faithful", False))

    @classmethod
    def of(cls, group: zarr.Group) -> DissectInfo:
        traces = group.attrs.get("traces")
        return cls(dict(group.attrs["config"]), list(traces) if traces is not None else None)

    @classmethod
    def read(cls, store: Store) -> DissectInfo:
        return cls.of(store.group(DISSECT))


@dataclass(frozen=True)
class Matches(Record):
    """Policy Dissection's result, as ``dissect`` returns it and ``dissect --json`` prints it: for each attribute its
    nearest neuron by spectrum (``{attribute, trace, neuron, index, distance, sign}``), with the window used."""

    window: int
    faithful: bool
    matches: list[dict[str, Any]]

    def __repr__(self) -> str:
        pairs = ", ".join(f"{m['attribute']}: {m['neuron']}" for m in self.matches[:3])
        return f"Matches({pairs}{', ...' if len(self.matches) > 3 else ''})"
