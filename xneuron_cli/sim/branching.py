"""The branching engine: counterfactual futures of a snapshot, with an edit of the activations on for some steps.

An :class:`Edit` says what is done to the activations (offsets added, the X-neuron edit; overwrites written, Policy
Dissection's) and for how many steps from the branch's start. :func:`branch` runs one branch; :func:`branches` runs
many at once, each row bit for bit what :func:`branch` gives for it alone. Every step branches through these two:
``intervene`` (one-step interventions), ``edit``'s search and judging (:class:`~xneuron_cli.method.runner.EditRunner`,
also behind ``evaluate`` and the course's re-tuning) and the edit video (one branch, filmed step by step).

Lockstep (:func:`branches`, where the env has ``restore_many``/``step_many``): one batched policy forward per step
for the live branches, the simulator stepping them together. The forward runs ``by_row`` (each row what a batch-1
call gives: a plain batched matmul rounds differently in the last bits, which a branch's contacts can amplify far
beyond any useful tolerance). A branch whose env ended holds its last attributes and failure flag (an agent that
crashed stays where it crashed). Where the env steps its branches with the GIL released (``env.lanes`` > 1), the
branches are split into that many lanes run in threads (:class:`Lanes`), so that one lane's forward and
observations overlap another lane's physics.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from xneuron_cli.envs import Env
from xneuron_cli.neurons import flat_index
from xneuron_cli.policies import Policy
from xneuron_cli.sim.snapshots import Snapshot


@dataclass(frozen=True)
class Edit:
    """What a branch does to the activations while the edit is on: ``offset`` (N,) added, ``overwrite`` (N,) written
    where it is not NaN; either may be None. For :func:`branches`, each may instead have one row per branch (B, N).
    ``steps``: the edit is on for the branch's first ``steps`` steps (1: an intervention), None: every step.
    ``action`` (A,) or (B, A): added to the policy's action instead, clipped to the env's bounds (the screen's
    sensitivity of the attributes to the action, method/screen.py)."""

    offset: np.ndarray | None = None
    overwrite: np.ndarray | None = None
    steps: int | None = 1
    action: np.ndarray | None = None

    def on(self, k: int) -> bool:
        """Whether the edit is on at step ``k`` of the branch."""
        return self.steps is None or k < self.steps

    @property
    def rows(self) -> int:
        """How many branches the rows are for."""
        rows = next(r for r in (self.offset, self.overwrite, self.action) if r is not None)
        return len(rows)

    @classmethod
    def of_neurons(cls, edits: dict[str, float], layer_sizes: Sequence[int], steps: int | None) -> Edit:
        """The edit adding ``edits`` (neuron ``L:i`` -> value, as an edit result's ``edits``) on for ``steps`` steps."""
        offset = np.zeros(sum(layer_sizes), np.float32)
        for neuron, value in edits.items():
            offset[flat_index(neuron, layer_sizes)] = value
        return cls(offset, None, steps)


class Branch(NamedTuple):
    attributes: np.ndarray  # (steps, M) after each step
    failed: np.ndarray  # (steps,) the env's failure flag of each step (a crash, a fall)
    ended: bool  # whether the env ended the branch


class Branches(NamedTuple):
    attributes: np.ndarray  # (B, steps, M)
    failed: np.ndarray  # (B, steps)
    ended: np.ndarray  # (B,)


def branch(env: Env, policy: Policy, snapshot: Snapshot, edit: Edit, steps: int,
           before_step: Callable[[int], None] | None = None) -> Branch:  # fmt: skip
    """Restore ``snapshot`` and run ``steps`` steps with ``edit``; ``before_step(k)`` is called before each step the
    branch takes (a video films the env there). After the env ends the branch, its last attributes and failure
    flag are held and no more steps are taken."""
    state, obs = snapshot
    env.restore(state)
    out = np.empty((steps, len(env.attribute_names)))
    failed = np.zeros(steps, bool)
    for k in range(steps):
        if before_step is not None:
            before_step(k)
        on = edit.on(k)
        action, _ = policy.act(obs, edit.offset if on else None, edit.overwrite if on else None)
        if on and edit.action is not None:
            action = _pushed(env, action, edit.action)
        obs, _, done, info = env.step(action)
        out[k] = env.attributes()
        failed[k] = env.failed(info)
        if done:
            out[k + 1 :] = out[k]
            failed[k + 1 :] = failed[k]
            return Branch(out, failed, True)
    return Branch(out, failed, False)


class Lanes:
    """The threads that run lockstep lanes, made on first use and kept by their owner (a run, an edit's runner) for
    all its calls to :func:`branches`."""

    def __init__(self) -> None:
        self._pool: ThreadPoolExecutor | None = None

    def map(self, fn: Callable, parts: list) -> list:
        if self._pool is None or self._pool._max_workers < len(parts):
            self._pool = ThreadPoolExecutor(len(parts), thread_name_prefix="xneuron-lane")
        return list(self._pool.map(fn, parts))


def branches(env: Env, policy: Policy, snapshots: Snapshot | list[Snapshot], edit: Edit, steps: int,
             lanes: Lanes | None = None) -> Branches:  # fmt: skip
    """Many branches at once, row b from ``snapshots[b]`` (or every row from one ``(state, obs)``) with row b of
    ``edit``: each row bit for bit what :func:`branch` gives for it alone (module docstring). ``lanes``: the
    caller's lane threads (a temporary set where none is given)."""
    count = edit.rows
    if isinstance(snapshots, tuple):
        snapshots = [snapshots] * count
    env.restore_many([state for state, _ in snapshots])
    obs = np.stack([o for _, o in snapshots])
    out = np.empty((count, steps, len(env.attribute_names)))
    failed, ended = np.zeros((count, steps), bool), np.zeros(count, bool)
    run = lambda rows: _lockstep(env, policy, obs, edit, rows, out, failed, ended)  # noqa: E731
    n_lanes = min(env.lanes, count)
    if n_lanes == 1:
        run(np.arange(count))
    else:
        (lanes or Lanes()).map(run, np.array_split(np.arange(count), n_lanes))
    return Branches(out, failed, ended)


def _lockstep(env: Env, policy: Policy, obs: np.ndarray, edit: Edit, rows: np.ndarray, out: np.ndarray, failed: np.ndarray,
              was_ended: np.ndarray) -> None:  # fmt: skip
    """Branches ``rows`` of ``env`` (restored) into ``out[rows]``, ``failed[rows]`` and ``was_ended[rows]``."""
    observations = obs[rows].copy()
    live = np.arange(len(rows))
    for k in range(out.shape[1]):
        on = edit.on(k)
        add = edit.offset[rows[live]] if on and edit.offset is not None else None
        write = edit.overwrite[rows[live]] if on and edit.overwrite is not None else None
        actions, _ = policy.act(observations[live], add, write, by_row=True)
        if on and edit.action is not None:
            actions = _pushed(env, actions, edit.action[rows[live]])
        observations[live], done, out[rows[live], k], failed[rows[live], k] = env.step_many(rows[live], actions)
        ended = rows[live[done]]
        was_ended[ended] = True
        out[ended, k + 1 :] = out[ended, k : k + 1]
        failed[ended, k + 1 :] = failed[ended, k : k + 1]
        live = live[~done]
        if not live.size:
            break


def _pushed(env: Env, actions: np.ndarray, push: np.ndarray) -> np.ndarray:
    """``actions`` plus ``push``, clipped to the env's action bounds as a policy's own actions are."""
    return np.clip(actions + push, env.action_low, env.action_high).astype(actions.dtype)
