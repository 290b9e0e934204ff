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
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from xneuron_cli.commands.agent import CommandedAgent
from xneuron_cli.commands.files import CommandsFile, check_fits, load_commands
from xneuron_cli.sim.pair import open_pair


class CommandedEnv(gym.Env):
    """``env`` driven by ``policy`` with ``commands`` as the action space (``Discrete(1 + commands)``).

    ``info`` carries the command applied at the step and the env's kinematic attributes by name.
    ``terminated`` is the env's own end of episode (crash, fall, destination, its time limit).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, env: str, policy: str, commands: CommandsFile | str | Path, env_kwargs: dict | None = None) -> None:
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
