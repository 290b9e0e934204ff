"""Table I: a walker steered through a checkpoint course by a scripted commander (:mod:`xneuron_cli.experiments.
commanders`) with each method's turn edits, or by Policy Dissection's heading PID; the original policy gets no commands."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from xneuron_cli.commands.agent import CommandedAgent
from xneuron_cli.commands.files import CommandsFile
from xneuron_cli.config import CourseRun
from xneuron_cli.envs import Env, make_env
from xneuron_cli.errors import XNeuronError
from xneuron_cli.experiments.commanders import (
    COURSE_ALIASES, CommandCount, CourseCommander, GradedCommander, HeadingPID, agents, bearing_error, travel_heading,
)  # fmt: skip
from xneuron_cli.method.rollout import episode_seed
from xneuron_cli.policies import Policy
from xneuron_cli.sim.pair import fit_policy
from xneuron_cli.sim.units import run_units

COURSE_ENV = "gym:Ant-v5"


def passed_checkpoints(path: np.ndarray, checkpoints: Sequence[Sequence[float]], radius: float) -> list[int]:
    """The course scorer: the indices into ``path`` (N, 2) at which each checkpoint was reached, in order (a
    checkpoint counts only once the ones before it are passed; within ``radius`` m of it)."""
    reached: list[int] = []
    for t, xy in enumerate(np.asarray(path, np.float64)):
        if len(reached) < len(checkpoints):
            reached += _reached(xy, t, checkpoints[len(reached)], radius)
    return reached


def _reached(xy: np.ndarray, t: int, checkpoint: Sequence[float], radius: float) -> list[int]:
    """``[t]`` if ``xy`` is within ``radius`` of ``checkpoint``, else ``[]``: the one rule of the course scorer."""
    return [t] if np.linalg.norm(np.asarray(xy, np.float64) - np.asarray(checkpoint, np.float64)) < radius else []


def _course_names(agent: CommandedAgent | None, method: str) -> dict[str, str]:
    if agent is None:
        return {}
    names = {want: next((n for n in aliases if n in agent.names), None) for want, aliases in COURSE_ALIASES.items()}
    if not any(names.values()):
        raise XNeuronError(f"method {method!r} has no turn_left or turn_right command (nor locomotion_turn_left/right)")
    return {k: v for k, v in names.items() if v}


def course_episode(
    env: Env,
    policy: Policy,
    agent: CommandedAgent | HeadingPID | None,
    seed: int,
    run: CourseRun,
    method: str = "",
    frames: list | None = None,
    every: int = 2,
) -> dict:
    """One episode: until every checkpoint is passed, the body falls (the env ends it) or ``max_steps``.

    ``run`` gives the checkpoints, their radius, ``max_steps`` and the commanders' settings. ``agent``: a
    method's commands (a sustained one is steered by :class:`GradedCommander`, pulses by
    :class:`CourseCommander`), Policy Dissection's :class:`HeadingPID`, or None (the original policy).
    ``path`` (steps+1, 2) is the torso's xy after reset and after each step; ``reached_at`` the step
    (index into ``path``) at which each checkpoint passed was reached. ``frames``, if given, collects a
    rendered frame every ``every`` steps (the env must render to arrays).
    """
    commander = None
    if isinstance(agent, CommandedAgent):
        names = _course_names(agent, method)
        held = any(agent.commands.commands[n].sustained for n in names.values())
        commander = (
            GradedCommander(names, max_hold=run.max_hold or 10**9, rest=run.rest, start=run.command_from or 0) if held
            else CourseCommander(names, run.threshold, run.rest)
        )  # fmt: skip
        agent.cancel()
    elif isinstance(agent, HeadingPID):
        agent.reset()
    checkpoints = run.checkpoints
    obs, count, reward, done = env.reset(seed), CommandCount(), 0.0, False
    path, reached = [env.root_position()], []
    while len(path) <= run.max_steps and len(reached) < len(checkpoints):
        target = checkpoints[len(reached)]
        if commander is not None:
            commander.step(agent, path[-1], travel_heading(path, env), target)
            action = agent.act(obs)
            count.add(agent.applied)
        elif agent is not None:
            agent.update(-bearing_error(path[-1], travel_heading(path, env), target))
            action = agent.act(policy, obs)
            count.add(None)
        else:
            action = policy.act(obs)[0]
        obs, r, done, _ = env.step(action)
        reward += r
        path.append(env.root_position())
        if frames is not None and (len(path) - 1) % every == 0:
            env.follow()
            frames.append(env.frame())
        reached += _reached(path[-1], len(path) - 1, checkpoints[len(reached)], run.radius)
        if done:
            break
    xy = np.array(path)
    return {
        "seed": seed, "checkpoints": len(reached), "success": len(reached) == len(checkpoints),
        "fell": bool(done), "steps": len(path) - 1, "distance": float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()),
        "reward": reward, "commands": count.onsets, "command_steps": count.steps, "reached_at": reached, "path": xy,
    }  # fmt: skip


def course(policy: Policy | str, methods: Mapping[str, CommandsFile | HeadingPID | None], run: CourseRun | None = None,
           env: str = COURSE_ENV, env_kwargs: dict | None = None, video: tuple[str, str | Path] | None = None,
           workers: int = 1) -> list[dict]:  # fmt: skip
    """Table I: one row per method over the same episode seeds.

    The default course (``config.DEFAULT_CHECKPOINTS``, radius 1.5 m): 8 m straight ahead, then 10 m at 53 deg
    to the right, then 8 m straight on at 0 deg (53 deg back to the left); 26 m in all, sized for the
    bundled ant-forward. Measured with the current one (step 266,156; seed 7, 6 episodes, 1000 steps):
    alone it passes x = 8 m within 0.9 m of the axis and reaches the first checkpoint in 6 of 6
    episodes, never the second (it walks on straight, 72-133 m), falling in 1 of 6. (The first course,
    6.5 m at radius 0.75 m, was sized for an earlier, weaker walker; the walker bundled for a while in
    between, step 228,168, was 1.2-1.8 m to the side at x = 8 m and missed the first checkpoint alone in
    3 of 4 episodes.) Another walker may need another course: give ``run`` other ``checkpoints`` and ``radius``.

    A method is a commands file (its turns pulsed, or held while wanted if they are sustained), a
    :class:`HeadingPID` (Policy Dissection's tracking mode) or None (the original policy).

    Row: mean ``checkpoints`` passed (in order), ``success_rate`` (all passed), mean ``distance``
    travelled (path length of the torso in the ground plane, m), mean ``reward`` (the env's), ``falls``
    (episodes the env ended: the body fell), mean ``commands`` issued, each episode in ``per_episode``
    (without its path), and ``paths``: each episode's torso xy, for plots. ``video`` ``(method, file)``
    films that method's first episode (a second, rendering run of it) into an mp4.

    ``workers`` > 1 (with ``policy`` a file or bundled name) runs the rows and the video in that many processes,
    the video first (rendering is the longest part): every episode starts from its seed on its own env, so
    the rows are the same, in the same order.
    """
    run, env_kwargs = run or CourseRun(), env_kwargs or {}
    parts = ([("video", *video)] if video is not None else []) + [("row", method) for method in methods]
    if workers > 1 and isinstance(policy, str) and len(parts) > 1:
        _parts(policy, methods, run, env, env_kwargs, [])  # the env and methods checked here, before any worker starts
        units = [(k, methods, run, env, env_kwargs, part) for k, part in enumerate(parts)]
        done = dict(run_units(_course_unit, policy, units, workers))
    else:
        done = dict(enumerate(_parts(policy, methods, run, env, env_kwargs, parts)))
    return [done[k] for k, part in enumerate(parts) if part[0] == "row"]


def _parts(policy: Policy | str, methods: Mapping, run: CourseRun, env: str, env_kwargs: dict, parts: list[tuple]) -> list:
    """Each part on one env: ``("row", method)`` its row of the table, ``("video", method, file)`` the film."""
    sim = make_env(env, env_kwargs)
    try:
        if not sim.free_root:
            raise XNeuronError(f"the checkpoint course needs a MuJoCo walker with a free root joint (e.g. {COURSE_ENV}), not {env}")
        pol = fit_policy(sim, policy)
        pids = {name: m for name, m in methods.items() if isinstance(m, HeadingPID)}
        steered = {**agents(pol, {k: v for k, v in methods.items() if k not in pids}, env), **pids}
        out = []
        for kind, method, *path in parts:
            if kind == "video":
                out.append(_course_video(pol, steered[method], env, env_kwargs, episode_seed(run.seed, 0), run, method, path[0]))
                continue
            runs = [course_episode(sim, pol, steered[method], episode_seed(run.seed, e), run, method) for e in range(run.episodes)]
            out.append({"method": method, **_course_means(runs, len(run.checkpoints)), "paths": [r["path"] for r in runs]})
        return out
    finally:
        sim.close()


def _course_unit(policy: str, unit: tuple) -> tuple[int, dict | Path]:
    """One part of :func:`course` as a work unit (any process): ``(index, methods, run, env, env_kwargs, part)``."""
    k, methods, run, env, env_kwargs, part = unit
    return k, _parts(policy, methods, run, env, env_kwargs, [part])[0]


def _course_video(policy: Policy, agent, env: str, env_kwargs: dict, seed: int, run: CourseRun, method: str,
                  path: str | Path) -> Path:  # fmt: skip
    """The episode rerun in an env that renders, every other step filmed, the method and checkpoints captioned."""
    from xneuron_cli.outputs.video import caption, fps, write_mp4

    # seen from behind and above, the camera's look-at moved onto the torso at every frame (course_episode):
    # the course is tens of metres long, and gymnasium's renderer resets any tracking camera to a free one
    camera = {"distance": 9.0, "elevation": -35.0, "azimuth": 180.0}
    sim = make_env(env, {**env_kwargs, "render_mode": "rgb_array", "default_camera_config": camera})
    try:
        frames: list = []
        episode = course_episode(sim, policy, agent, seed, run, method, frames, every=2)
        rate = max(fps(sim) // 2, 5)
    finally:
        sim.close()
    label = f"{method}: {episode['checkpoints']}/{len(run.checkpoints)} checkpoints" + (", fell" if episode["fell"] else "")
    return write_mp4([caption(f, [label], (30, 30, 30)) for f in frames], path, rate)


def _course_means(runs: list[dict], total: int) -> dict:
    mean = lambda k: float(np.mean([r[k] for r in runs]))
    return {
        "episodes": len(runs), "checkpoints_total": total, "checkpoints": mean("checkpoints"),
        "success_rate": mean("success"), "distance": mean("distance"), "reward": mean("reward"),
        "falls": int(sum(r["fell"] for r in runs)), "commands": mean("commands"),
        "per_episode": [{k: v for k, v in r.items() if k != "path"} for r in runs],
    }  # fmt: skip
