"""Behavioural commands: named neuron edits a human (or a script) switches on, and an agent that applies them.

A command is what the paper's human-AI shared control gives the agent (Fig. 4: "turn left" from step 50
to 60): one or several neuron edits that stay on for the command's hold time. An edit adds its value to
the activation (``mode: add``, ``L:i += e``: the X-neuron edit) or overwrites the activation with it
(``mode: set``, ``L:i = e``: Policy Dissection's edit), so both methods drive the agent through one format. A commands file
keeps them, each with the key that triggers it; :func:`commands_from_store` writes one from the edits that
``locate`` and ``edit`` found. :class:`CommandedAgent` is the policy with a switchable command on top: the
live player, the scripted player and any Python caller drive the agent through it.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from xneuron_cli.config import one_line, read_model
from xneuron_cli.errors import XNeuronError
from xneuron_cli.neurons import flat_index

if TYPE_CHECKING:  # torch is heavy: `xneuron commands` needs no policy
    from xneuron_cli.policies import Policy

DEFAULT_HOLD = 10
#: The hold of a sustained command: longer than any episode.
SUSTAINED = 2**62
#: Keys the player keeps for itself: reset, quit.
RESERVED_KEYS = ("r", "q", "escape")
#: Keys ``xneuron commands`` gives the four driving commands; other commands get "1", "2", ...
DEFAULT_KEYS = {"turn_left": "left", "turn_right": "right", "accelerate": "up", "decelerate": "down"}

_NAME = r"^[A-Za-z0-9_.-]+$"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class NeuronEdit(_Model):
    neuron: str = Field(description="L:i")
    value: float
    mode: Literal["add", "set"] = Field(default="add", description="add: h += value (X-neuron); set: h = value (Policy Dissection)")

    @field_validator("neuron")
    @classmethod
    def _form(cls, neuron: str) -> str:
        if not re.fullmatch(r"\d+:\d+", neuron):
            raise ValueError(f"neuron {neuron!r} is not of the form L:i (layer:index), e.g. 0:17")
        return neuron


class Command(_Model):
    key: str = Field(min_length=1, description="a pygame key name: left, up, a, 1, space, ...")
    edits: list[NeuronEdit] = Field(min_length=1)
    hold: int = Field(default=DEFAULT_HOLD, gt=0, description="steps the command stays on after its key")
    sustained: bool = Field(default=False, description="on until cancelled or replaced (its key toggles it); hold unused")
    description: str | None = None

    @field_validator("edits")
    @classmethod
    def _one_set_per_neuron(cls, edits: list[NeuronEdit]) -> list[NeuronEdit]:
        """A set edit decides the activation alone: a second edit of its neuron would be silently lost."""
        for e in edits:
            if e.mode == "set" and sum(o.neuron == e.neuron for o in edits) > 1:
                raise ValueError(f"neuron {e.neuron} has a set edit and another edit in one command; keep one")
        return edits

    @field_validator("key")
    @classmethod
    def _known_key(cls, key: str) -> str:
        key = key.lower()
        if key in RESERVED_KEYS:
            raise ValueError(f"key {key!r} is reserved (r resets, q and escape quit); pick another")
        key_code(key)
        return key


class CommandsFile(_Model):
    """A commands file. ``env`` and ``policy_fingerprint`` (when given) refuse use with another env or weights."""

    env: str | None = None
    policy_fingerprint: str | None = None
    store: str | None = Field(default=None, description="the store the edits came from (records go beside it)")
    commands: dict[str, Command] = Field(min_length=1)

    @field_validator("commands")
    @classmethod
    def _names(cls, commands: dict[str, Command]) -> dict[str, Command]:
        for name in commands:
            if not re.match(_NAME, name):
                raise ValueError(f"command name {name!r} may use only letters, digits, _ . -")
        return commands

    @model_validator(mode="after")
    def _distinct_keys(self) -> CommandsFile:
        seen: dict[str, str] = {}
        for name, command in self.commands.items():
            if command.key in seen:
                raise ValueError(f"commands {seen[command.key]} and {name} both use key {command.key!r}")
            seen[command.key] = name
        return self


def key_code(name: str) -> int:
    """The pygame key code of a key name; a ValueError (for pydantic) naming the key if pygame knows none."""
    import os
    import warnings

    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    import pygame

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "pygame.init() has not been called": key names need no display
            return int(pygame.key.key_code(name))
    except ValueError:
        raise ValueError(f"unknown key {name!r}; use a pygame key name such as left, up, a, 1, space") from None


def message(exc: ValidationError) -> str:
    """pydantic's first error on one line as ``field: message``, without its "Value error, " prefix."""
    text = one_line(exc).replace("Value error, ", "")
    return text.removeprefix("value: ") if not exc.errors()[0]["loc"] else text


def load_commands(path: str | Path) -> CommandsFile:
    """Read and validate a commands file (docs/play.md)."""
    hint = "write one with `xneuron commands --store STORE --from-edits NAME ...`"
    return read_model(Path(path), CommandsFile, "commands file", hint, "with a `commands:` mapping; see docs/play.md", message)


def save_commands(commands: CommandsFile, path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(commands.model_dump(exclude_none=True), sort_keys=False))


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def assign_keys(names: Sequence[str], keys: dict[str, str]) -> dict[str, str]:
    """Keys for ``names``: the given ones, then :data:`DEFAULT_KEYS`, then the free digits 1-9, 0."""
    unknown = sorted(set(keys) - set(names))
    if unknown:
        raise XNeuronError(f"--keys names {', '.join(unknown)}, which is not among --from-edits; drop it or add the edit")
    chosen = {n: keys[n] for n in names if n in keys}
    for n in names:
        if n not in chosen and DEFAULT_KEYS.get(n) not in chosen.values() and n in DEFAULT_KEYS:
            chosen[n] = DEFAULT_KEYS[n]
    digits = [d for d in "1234567890" if d not in chosen.values()]
    for n in names:
        if n not in chosen:
            if not digits:
                raise XNeuronError("more than 10 commands need keys; give them with --keys NAME=KEY")
            chosen[n] = digits.pop(0)
    return chosen


def commands_from_store(store, names: Sequence[str], keys: dict[str, str] | None = None) -> CommandsFile:
    """A commands file from the fine-tuned edits ``edit/<name>`` in ``store``: one command each, with the edit's
    neurons and values (one neuron, or a located set).

    The hold is the edit's own duration: that is the window its value was tuned for. An edit tuned to stay on
    to the end of the episodes (``edit --duration end``) becomes a sustained command.
    """
    if not names:
        raise XNeuronError("name at least one edit with --from-edits, e.g. --from-edits turn_left turn_right")
    rollout = store.group("rollout")
    assigned = assign_keys(names, keys or {})
    commands = {}
    names = list(dict.fromkeys(names))
    for name in names:
        if not store.has(f"edit/{name}"):
            example = Path("examples/targets") / f"{name}.yaml"
            target = example if example.is_file() else f"TARGET.yaml (a target file with name: {name})"
            raise XNeuronError(
                f"{store.path} has no finished edit {name!r}; make it with `xneuron edit --store {store.path} --target {target}`"
            )
        result = store.group(f"edit/{name}").attrs["result"]
        edits = result.get("edits") or {result["neuron"]: result["value"]}
        sustained = result["start"] + result["duration"] >= rollout.attrs["config"]["steps"]
        commands[name] = {
            "key": assigned[name],
            "edits": [{"neuron": neuron, "value": value} for neuron, value in edits.items()],
            "hold": result["duration"],
            "sustained": sustained,
            "description": f"edit/{name} of {Path(store.path).name}: " + ", ".join(f"{n} += {v:.4g}" for n, v in edits.items()),
        }
    try:
        return CommandsFile(
            env=rollout.attrs["config"]["env"],
            policy_fingerprint=rollout.attrs["config"]["policy_fingerprint"],
            store=str(Path(store.path).resolve()),
            commands=commands,
        )
    except ValidationError as exc:
        raise XNeuronError(f"--keys: {message(exc)}") from None


def check_fits(commands: CommandsFile, source: str, env_spec: str, policy: Policy) -> None:
    """Refuse commands made for another env or other weights, and neurons the policy does not have."""
    if commands.env is not None and commands.env != env_spec:
        raise XNeuronError(f"{source} was made for env {commands.env}, not {env_spec}; pass --env {commands.env}")
    if commands.policy_fingerprint is not None and commands.policy_fingerprint != policy.fingerprint:
        raise XNeuronError(
            f"{source} was made for other policy weights than {policy.source}; pass the policy its store was made with"
        )
    for name, command in commands.commands.items():
        for e in command.edits:
            try:
                flat_index(e.neuron, policy.layer_sizes)
            except XNeuronError as exc:
                raise XNeuronError(f"{source}: command {name}: {exc}") from None


def edit_label(edit: NeuronEdit) -> str:
    """The column label of an edit in :attr:`CommandedAgent.neurons`: ``L:i`` when added, ``L:i=`` when set."""
    return edit.neuron if edit.mode == "add" else f"{edit.neuron}="


class CommandedAgent:
    """A policy plus one switchable command: ``act`` applies the active command's edits to the activations.

    One command is on at a time; triggering another replaces it. A command triggered before ``act`` at
    step t is on from step t for its hold (or the given number of steps), as the paper's left-turn
    instruction is on from step 50 to 60.
    """

    def __init__(self, policy: Policy, commands: CommandsFile) -> None:
        self.policy, self.commands = policy, commands
        self.names = list(commands.commands)
        #: Every (neuron, mode) any command edits, in first-use order (:func:`edit_label`): the columns of
        #: :attr:`last_edits`. A neuron added by one command and set by another has two columns.
        self.neurons = list(dict.fromkeys(edit_label(e) for c in commands.commands.values() for e in c.edits))
        self.offsets = {name: self._vector(c, "add") for name, c in commands.commands.items()}
        self.overwrites = {name: self._vector(c, "set") for name, c in commands.commands.items()}
        self.active: str | None = None
        self.remaining = 0
        #: The command applied by the last ``act`` and its edits per column of :attr:`neurons`: the value
        #: added (0 when off) or the value written (NaN when off).
        self.applied: str | None = None
        self.last_edits = self._edits_of(None)

    def _vector(self, command: Command, mode: str) -> np.ndarray | None:
        """The (N,) offset (add, 0 elsewhere) or overwrite (set, NaN elsewhere) of ``command``; None if it has none."""
        edits = [e for e in command.edits if e.mode == mode]
        if not edits:
            return None
        vector = np.full(self.policy.n_neurons, 0.0 if mode == "add" else np.nan, np.float32)
        for e in edits:
            k = flat_index(e.neuron, self.policy.layer_sizes)
            vector[k] = (vector[k] if mode == "add" else 0.0) + np.float32(e.value)
        return vector

    def trigger(self, name: str, steps: int | None = None) -> None:
        """Switch command ``name`` on for ``steps`` (default: its hold; a sustained command: until cancelled or
        replaced) from the next ``act``."""
        if name not in self.offsets:
            raise XNeuronError(f"unknown command {name!r}; the commands are {', '.join(self.names)}")
        command = self.commands.commands[name]
        default = SUSTAINED if command.sustained else command.hold
        self.active, self.remaining = name, int(steps if steps is not None else default)

    def cancel(self) -> None:
        self.active, self.remaining = None, 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The action for ``obs`` with the active command's edits applied; counts its hold down by one step."""
        name = self.active
        action, _ = self.policy.act(obs, *((self.offsets[name], self.overwrites[name]) if name else (None, None)))
        self.applied, self.last_edits = name, self._edits_of(name)
        self.remaining -= 1
        if self.remaining <= 0:
            self.cancel()
        return action

    def _edits_of(self, name: str | None) -> np.ndarray:
        values = np.array([np.nan if label.endswith("=") else 0.0 for label in self.neurons], np.float32)
        for e in self.commands.commands[name].edits if name else []:
            k = self.neurons.index(edit_label(e))
            values[k] = (values[k] if e.mode == "add" else 0.0) + np.float32(e.value)
        return values
