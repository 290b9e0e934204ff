"""Fig. 3: shared control across traffic densities. The scripted driver (:class:`~xneuron_cli.experiments.commanders.
DrivingCommander`) stands in for the human and gives behavioural commands; each method turns them into its own neuron
edits.

The paper compares the original policy, Policy Dissection and X-neuron when a human gives behavioural commands
(Fig. 3: driving across seven traffic densities with obstacles; Table I, :mod:`xneuron_cli.experiments.course`: a
walk-forward quadruped through a course with turns). Here a deterministic commander plays the human, so the same
inputs give the same rows and every method meets the same situations. A method is a
:class:`~xneuron_cli.commands.files.CommandsFile` (its edits add or set activations) or ``None``: the original
policy, which gets no commands at all (0 commands issued).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from xneuron_cli.commands.agent import CommandedAgent
from xneuron_cli.commands.files import CommandsFile
from xneuron_cli.config import DriveRun
from xneuron_cli.envs import Env, make_env
from xneuron_cli.errors import XNeuronError
from xneuron_cli.experiments.commanders import CommandCount, DriveRules, DrivingCommander, agents
from xneuron_cli.method.rollout import episode_seed
from xneuron_cli.policies import Policy
from xneuron_cli.sim.pair import fit_policy
from xneuron_cli.sim.units import run_units

DRIVE_ENV = "metadrive-like"


def _step(agent: CommandedAgent | None, policy: Policy, obs: np.ndarray, command: str | None) -> np.ndarray:
    """The action: the plain policy's (no agent), else the agent's with ``command`` on for this one step."""
    if agent is None:
        return policy.act(obs)[0]
    if command:
        agent.trigger(command, steps=1)
    else:
        agent.cancel()
    return agent.act(obs)


def drive_episode(env: Env, policy: Policy, agent: CommandedAgent | None, seed: int, rules: DriveRules | None = None) -> dict:
    """One episode to the env's own end (destination, off road, its ``max_steps``); the commander acts if ``agent``."""
    commander = DrivingCommander(agent.names if agent else (), rules or DriveRules())
    obs, count, reward, steps = env.reset(seed), CommandCount(), 0.0, 0
    while True:
        command = commander(env.road()) if agent else None
        count.add(command)
        obs, r, done, info = env.step(_step(agent, policy, obs, command))
        reward, steps = reward + r, steps + 1
        if done:
            break
    return {
        "seed": seed, "success": bool(info["success"]), "total_cost": float(info["total_cost"]),
        "crashes": int(info["crashes"]), "off_road": bool(info["off_road"]), "steps": steps,
        "time_s": steps / env.real_time_fps(), "reward": reward,
        "commands": count.onsets, "command_steps": count.steps, "lane_changes": int(info["lane_changes"]),
    }  # fmt: skip


def drive(policy: Policy | str, methods: Mapping[str, CommandsFile | None], run: DriveRun | None = None,
          rules: DriveRules | None = None, workers: int = 1) -> list[dict]:  # fmt: skip
    """Fig. 3: one row per (density, method), every method on the same episode seeds (``episode_seed``).

    Row: ``success_rate``, mean ``total_cost`` (collisions + off road), ``time_s`` the mean time to the
    destination over the successful episodes only (None if none succeeded), mean ``reward``, mean
    ``commands`` issued (onsets) and ``command_steps``, and each episode's figures in ``per_episode``.
    ``workers`` > 1 (with ``policy`` a file or bundled name) drives the densities in that many processes:
    each density is its own env and episodes, so the rows are the same, in the same order.
    """
    from xneuron_cli.envs.driving import DENSITY_HEADWAY  # highway-env: only when driving

    run = run or DriveRun()
    if any(d not in range(len(DENSITY_HEADWAY)) for d in run.densities):
        raise XNeuronError(f"densities must be traffic levels 0..{len(DENSITY_HEADWAY) - 1}, got {run.densities}")
    if workers > 1 and isinstance(policy, str) and len(run.densities) > 1:
        # the densest first: they take longest, so the processes finish together
        units = sorted(((k, int(d), dict(methods), run, rules) for k, d in enumerate(run.densities)), key=lambda u: -u[1])
        done = dict(run_units(_drive_unit, policy, units, workers))
        return [row for k in range(len(run.densities)) for row in done[k]]
    return [row for d in run.densities for row in _drive_density(policy, methods, run, rules, int(d))]


def _drive_density(policy: Policy | str, methods: Mapping[str, CommandsFile | None], run: DriveRun, rules: DriveRules | None,
                   density: int) -> list[dict]:  # fmt: skip
    """The rows of one density: each method's episodes on its own env."""
    env = make_env(DRIVE_ENV, {"density": density, "obstacles": int(run.obstacles), "max_steps": int(run.max_steps)})
    try:
        pol = fit_policy(env, policy)
        rows = []
        for method, agent in agents(pol, methods, DRIVE_ENV).items():
            runs = [drive_episode(env, pol, agent, episode_seed(run.seed, e), rules) for e in range(run.episodes)]
            rows.append({"density": density, "method": method, **_drive_means(runs)})
        return rows
    finally:
        env.close()


def _drive_unit(policy: str, unit: tuple) -> tuple[int, list[dict]]:
    """:func:`_drive_density` as a work unit (any process): ``(index, density, methods, run, rules)``."""
    k, density, methods, run, rules = unit
    return k, _drive_density(policy, methods, run, rules, density)


def _drive_means(runs: list[dict]) -> dict:
    times = [r["time_s"] for r in runs if r["success"]]
    mean = lambda k: float(np.mean([r[k] for r in runs]))
    return {
        "episodes": len(runs), "successes": len(times), "success_rate": len(times) / len(runs),
        "total_cost": mean("total_cost"), "time_s": float(np.mean(times)) if times else None,
        "reward": mean("reward"), "commands": mean("commands"), "command_steps": mean("command_steps"),
        "per_episode": runs,
    }  # fmt: skip


# --------------------------------------------------------------------------------------------- course
