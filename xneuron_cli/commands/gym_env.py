"""Drive an edited policy from other code: a gymnasium env whose actions are neuron-edit commands.

The trained policy keeps driving; each step's action chooses which command (a set of neuron edits, as
``xneuron commands`` writes them) is on: 0 none, k the k-th command. A scripted commander, a person or a
higher-level learner can then steer the agent through its X-neurons without touching its weights::

    from xneuron_cli.commands.gym_env import CommandedEnv

    env = CommandedEnv("metadrive-like", "metadrive-like", "runs/demo.commands.yaml")
    obs, info = env.reset(seed=0)
    for t in range(100):
        obs, reward, terminated, truncated, info = env.step(1 if 50 <= t < 60 else 0)  # turn_left, Fig. 4

For per-step control without an env, :class:`xneuron_cli.commands.agent.CommandedAgent` is the policy with a
switchable command on top.

To run one edit that ``edit`` found in one's own gymnasium loop, :func:`apply` wraps the env: the edit is switched
on in the policy at the steps it was found for, and the loop calls the policy as it always does::

    env = apply(result, gym.make("xneuron/MetaDriveLike-v0"), policy)
    obs, info = env.reset(seed=0)
    while not done:
        obs, reward, terminated, truncated, info = env.step(policy(obs))  # info["xneuron_edit"]: on at this step
"""

from __future__ import annotations

from contextlib import ExitStack
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from xneuron_cli.commands.agent import CommandedAgent
from xneuron_cli.commands.files import CommandsFile, check_fits, load_commands
from xneuron_cli.policies import Policy
from xneuron_cli.sim.pair import open_pair


class CommandedEnv(gym.Env):
    """``env`` driven by ``policy`` with ``commands`` as the action space (``Discrete(1 + commands)``).

    ``info`` carries the command applied at the step and the env's kinematic attributes by name.
    ``terminated`` is the env's own end of episode (crash, fall, destination, its time limit).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, env: str, policy: str | Policy, commands: CommandsFile | str | Path, env_kwargs: dict | None = None) -> None:
        self.sim, self.policy = open_pair(env, env_kwargs or {}, policy)
        if not isinstance(commands, CommandsFile):
            source, commands = str(commands), load_commands(commands)
        else:
            source = "commands"
        check_fits(commands, source, env, self.policy)
        self.agent = CommandedAgent(self.policy, commands)
        self.command_names = ["none", *self.agent.names]
        self.action_space = gym.spaces.Discrete(len(self.command_names))
        self.observation_space = self.sim.env.observation_space
        self._obs = np.zeros(self.sim.observation_size, np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._obs = self.sim.reset(0 if seed is None else seed)
        self.agent.cancel()
        return self._obs, {"attributes": self._attributes()}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        choice = int(action)
        if not 0 <= choice < len(self.command_names):
            raise ValueError(f"action {choice} is not a command; 0..{len(self.command_names) - 1}: {', '.join(self.command_names)}")
        if choice:
            self.agent.trigger(self.command_names[choice], steps=1)
        else:
            self.agent.cancel()
        self._obs, reward, done, info = self.sim.step(self.agent.act(self._obs))
        return self._obs, reward, done, False, {**info, "command": self.agent.applied, "attributes": self._attributes()}

    def _attributes(self) -> dict[str, float]:
        return dict(zip(self.sim.attribute_names, self.sim.attributes().tolist()))

    def close(self) -> None:
        self.sim.close()


class EditedEnv(gym.Wrapper):
    """A user's gymnasium env that switches a found edit on in ``policy`` for the steps ``start`` to
    ``start + duration - 1`` of each episode (counted from reset; by default the steps it was found for), so the
    policy's actions inside the user's own loop are the edited agent's. ``info["xneuron_edit"]`` says whether the
    action for the next step is edited; closing the wrapper (or the end of its ``with``) switches it off."""

    def __init__(self, env: gym.Env, policy: Policy, edits, start: int | None = None, duration: int | None = None) -> None:
        super().__init__(env)
        self.policy, self.edits = policy, edits
        self.start = int(getattr(edits, "start", 0) if start is None else start)
        self.duration = int(getattr(edits, "duration", 1 << 62) if duration is None else duration)
        policy.offset_of(edits)  # a one-line error now for a neuron the policy does not have
        self._on: ExitStack | None = None  # the open policy.edited block while the edit is on
        self._t = 0

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        obs, info = self.env.reset(**kwargs)
        self._t = 0
        return obs, {**info, "xneuron_edit": self._switch()}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._t += 1
        return obs, reward, terminated, truncated, {**info, "xneuron_edit": self._switch()}

    def _switch(self) -> bool:
        """The edit on in the policy iff the next action is step ``start`` .. ``start + duration - 1``."""
        wanted = self.start <= self._t < self.start + self.duration
        if wanted and self._on is None:
            self._on = ExitStack()
            self._on.enter_context(self.policy.edited(self.edits))
        elif not wanted:
            self._off()
        return wanted

    def _off(self) -> None:
        if self._on is not None:
            self._on.close()
            self._on = None

    def close(self) -> None:
        self._off()
        super().close()


def apply(result, env: gym.Env, policy: Policy, start: int | None = None, duration: int | None = None) -> EditedEnv:
    """``env`` wrapped so that ``result`` (an :class:`~xneuron_cli.store.records.EditResult`, or ``{neuron: value}``) is
    on in ``policy`` at the steps it was found for (or from ``start`` for ``duration`` steps) of each episode."""
    return EditedEnv(env, policy, result, start, duration)
