"""Commands files: named neuron edits a human (or a script) switches on, each with its key and hold time.

A command is what the paper's human-AI shared control gives the agent (Fig. 4: "turn left" from step 50
to 60): one or several neuron edits that stay on for the command's hold time. An edit adds its value to
the activation (``mode: add``, ``L:i += e``: the X-neuron edit) or overwrites the activation with it
(``mode: set``, ``L:i = e``: Policy Dissection's edit), so both methods drive the agent through one format. A commands file
keeps them, each with the key that triggers it; :func:`commands_from_store` writes one from the edits that
``locate`` and ``edit`` found. :class:`~xneuron_cli.commands.agent.CommandedAgent` is the policy with a switchable
command on top: the live player, the scripted player and any Python caller drive the agent through it.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import yaml
from pydantic import Field, ValidationError, field_validator, model_validator

from xneuron_cli.config import _Config, one_line, read_model
from xneuron_cli.errors import XNeuronError, setting, step_call
from xneuron_cli.neurons import flat_index
from xneuron_cli.store.records import EDIT, EditResult, RolloutInfo, edit_step

if TYPE_CHECKING:  # torch is heavy: `xneuron commands` needs no policy
    from xneuron_cli.policies import Policy

DEFAULT_HOLD = 10
#: Keys the player keeps for itself: reset, quit.
RESERVED_KEYS = ("r", "q", "escape")
#: Keys ``xneuron commands`` gives the four driving commands; other commands get "1", "2", ...
DEFAULT_KEYS = {"turn_left": "left", "turn_right": "right", "accelerate": "up", "decelerate": "down"}

_NAME = r"^[A-Za-z0-9_.-]+$"


class NeuronEdit(_Config):
    neuron: str = Field(description="L:i")
    value: float
    mode: Literal["add", "set"] = Field(default="add", description="add: h += value (X-neuron); set: h = value (Policy Dissection)")

    @field_validator("neuron")
    @classmethod
    def _form(cls, neuron: str) -> str:
        if not re.fullmatch(r"\d+:\d+", neuron):
            raise ValueError(f"neuron {neuron!r} is not of the form L:i (layer:index), e.g. 0:17")
        return neuron


class Command(_Config):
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


class CommandsFile(_Config):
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
    hint = f"write one with `{step_call('commands', store='STORE', names='NAME', rest='...')}`"
    return read_model(Path(path), CommandsFile, "commands file", hint, "with a `commands:` mapping; see docs/play.md", message)


def save_commands(commands: CommandsFile, path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(commands.model_dump(exclude_none=True), sort_keys=False))


def assign_keys(names: Sequence[str], keys: dict[str, str]) -> dict[str, str]:
    """Keys for ``names``: the given ones, then :data:`DEFAULT_KEYS`, then the free digits 1-9, 0."""
    unknown = sorted(set(keys) - set(names))
    if unknown:
        raise XNeuronError(f"{setting('keys')} names {', '.join(unknown)}, which is not among the edits named ({setting('names')}); drop it or add the edit")
    chosen = {n: keys[n] for n in names if n in keys}
    for n in names:
        if n not in chosen and DEFAULT_KEYS.get(n) not in chosen.values() and n in DEFAULT_KEYS:
            chosen[n] = DEFAULT_KEYS[n]
    digits = [d for d in "1234567890" if d not in chosen.values()]
    for n in names:
        if n not in chosen:
            if not digits:
                raise XNeuronError(f"more than 10 commands need keys; give them with {setting('keys', 'NAME=KEY')}")
            chosen[n] = digits.pop(0)
    return chosen


def _edit_text(result: EditResult) -> str:
    """``0:87 += 7.6`` per neuron edited; a feature's edit (a direction over its layer) by the feature's name."""
    if result.on_neurons:
        return ", ".join(f"{n} += {v:.4g}" for n, v in result.edits.items())
    return f"{result.neuron} x {result.value:.4g} (over {len(result.edits)} neurons)"


def commands_from_store(store, names: Sequence[str], keys: dict[str, str] | None = None) -> CommandsFile:
    """A commands file from the fine-tuned edits ``edit/<name>`` in ``store``: one command each, with the edit's
    neurons and values (one neuron, a located set, or a feature's direction over its layer's neurons).

    The hold is the edit's own duration: that is the window its value was tuned for. An edit tuned to stay on
    to the end of the episodes (``edit --duration end``) becomes a sustained command.
    """
    if not names:
        raise XNeuronError(f"name at least one edit ({setting('names')}), e.g. turn_left turn_right")
    info = RolloutInfo.read(store)
    assigned = assign_keys(names, keys or {})
    commands = {}
    names = list(dict.fromkeys(names))
    for name in names:
        if not store.has(edit_step(name)):
            example = Path("examples/targets") / f"{name}.yaml"
            target = example if example.is_file() else f"TARGET.yaml (a target file with name: {name})"
            raise XNeuronError(
                f"{store.path} has no finished {EDIT} {name!r}; make it with `{step_call('edit', store=store.path, target=target)}`"
            )
        result = EditResult.read(store, name)
        sustained = result.start + result.duration >= info.steps
        commands[name] = {
            "key": assigned[name],
            "edits": [{"neuron": neuron, "value": value} for neuron, value in result.edits.items()],
            "hold": result.duration,
            "sustained": sustained,
            "description": f"{edit_step(name)} of {Path(store.path).name}: " + _edit_text(result),
        }
    try:
        return CommandsFile(
            env=info.env,
            policy_fingerprint=info.policy_fingerprint,
            store=str(Path(store.path).resolve()),
            commands=commands,
        )
    except ValidationError as exc:
        raise XNeuronError(f"{setting('keys')}: {message(exc)}") from None


def check_fits(commands: CommandsFile, source: str, env_spec: str, policy: Policy) -> None:
    """Refuse commands made for another env or other weights, and neurons the policy does not have."""
    if commands.env is not None and commands.env != env_spec:
        raise XNeuronError(f"{source} was made for env {commands.env}, not {env_spec}; pass {setting('env', commands.env)}")
    if commands.policy_fingerprint is not None and commands.policy_fingerprint not in (policy.fingerprint, policy.file_sha256):
        raise XNeuronError(
            f"{source} was made for other policy weights than {policy.source}; pass the policy its store was made with"
        )
    for name, command in commands.commands.items():
        for e in command.edits:
            try:
                flat_index(e.neuron, policy.layer_sizes)
            except XNeuronError as exc:
                raise XNeuronError(f"{source}: command {name}: {exc}") from None
