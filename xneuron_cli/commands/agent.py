"""The policy with one switchable command on top: what the live player, the scripted player, the gym env and the
control experiments drive the agent through (commands files: :mod:`xneuron_cli.commands.files`)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from xneuron_cli.commands.files import Command, CommandsFile, NeuronEdit
from xneuron_cli.errors import XNeuronError
from xneuron_cli.neurons import flat_index

if TYPE_CHECKING:  # torch is heavy: the commands files need no policy
    from xneuron_cli.policies import Policy

#: The hold of a sustained command: longer than any episode.
SUSTAINED = 2**62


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
