"""Exact snapshots of recorded episodes: a moment's ``(state, obs)`` read from the rollout's recorded states, or
replayed from the episode's seed and actions (each replayed observation checked bit for bit against the
recording: that is what makes a branch from it a faithful counterfactual of the recorded episode)."""

from __future__ import annotations

import hashlib
import pickle
from collections.abc import Callable, Collection

import numpy as np

from xneuron_cli.envs import Env
from xneuron_cli.errors import XNeuronError
from xneuron_cli.policies import Policy

#: A snapshot: the env's exact state and the observation the policy sees in it.
Snapshot = tuple


def snapshot_digest(snapshot: Snapshot) -> bytes:
    """A digest of a snapshot's content (equal snapshots of two env instances digest alike; a state that pickles
    in another order only digests apart)."""
    return hashlib.sha1(pickle.dumps(snapshot, protocol=5)).digest()


def recorded_snapshot(rollout, s: int, t: int) -> Snapshot | None:
    """``(state, obs)`` before the action at step ``t`` of episode ``s``, read from the rollout's recorded
    states; None for a rollout without them (an env whose state is not a flat vector, or an older store)."""
    if "states" not in rollout:
        return None
    state = rollout["states"][s, t]
    return None if np.isnan(state).any() else (state, rollout["observations"][s, t])


def replay(
    env: Env, seed: int, actions: np.ndarray, observations: np.ndarray, until: int, stops: Collection[int] = (),
    start: tuple[int, Snapshot] | None = None, on_step: Callable[[int], None] | None = None,
) -> dict[int, Snapshot]:  # fmt: skip
    """Replay a recorded episode's actions up to step ``until``; snapshot ``(state, obs)`` at each step in ``stops``.

    Each replayed observation must equal the recorded one bit for bit (where one was recorded: not past the
    episode's end). ``start`` ``(t, (state, obs))``, an earlier snapshot of this episode, replays from step t
    instead of from reset. ``on_step(t)`` is called at each step t before its action (a video films it).
    """
    first, obs = 0, None
    if start is None:
        obs = env.reset(seed)
    else:
        first, (state, obs) = start
        env.restore(state)
    snapshots = {}
    for t in range(first, until + 1):
        if t < len(observations) and not np.isnan(observations[t]).all() and not np.array_equal(obs, observations[t]):
            raise XNeuronError(
                f"{env.name} did not replay episode seed {seed} exactly at step {t}: the env is not deterministic "
                "given its seed, so xneuron cannot branch from it"
            )
        if t in stops:
            snapshots[t] = (env.snapshot(), obs)
        if on_step is not None:
            on_step(t)
        if t < until:
            obs, _, _, _ = env.step(actions[t])
    return snapshots


def run_to(env: Env, policy: Policy, seed: int, start: int) -> Snapshot | None:
    """``(state, obs)`` at step ``start`` of the unedited episode of ``seed`` (a fresh one, not recorded); None if the
    env ends it before."""
    obs = env.reset(seed)
    for _ in range(start):
        action, _ = policy.act(obs)
        obs, _, done, _ = env.step(action)
        if done:
            return None
    return env.snapshot(), obs


def moment_snapshot(env: Env, rollout, s: int, t0: int) -> Snapshot:
    """``(state, obs)`` at step ``t0`` of recorded episode ``s``: the recorded state where the rollout has one, else
    replayed from reset."""
    return MomentSnapshots().at(env, rollout, s, t0)


class MomentSnapshots:
    """Snapshots at moments of recorded episodes, keeping the latest replayed one of each episode (by a caller's key),
    so that a later moment of that episode replays from it rather than from reset (a run's moments are sorted and
    run in order). At most ``kept`` episodes are kept: a long-lived worker (Dask) sees many stores."""

    def __init__(self, kept: int = 64) -> None:
        self.kept = kept
        self._latest: dict[tuple, tuple[int, Snapshot]] = {}

    def at(self, env: Env, rollout, s: int, t0: int, key: tuple | None = None) -> Snapshot:
        recorded = recorded_snapshot(rollout, s, t0)
        if recorded is not None:
            return recorded
        seed = int(rollout["episode_seeds"][s])
        start = self._latest.get(key) if key else None
        if start is not None and start[0] > t0:
            start = None
        snapshot = replay(env, seed, rollout["actions"][s], rollout["observations"][s], t0, {t0}, start)[t0]
        if key:
            self._latest.pop(key, None)
            self._latest[key] = (t0, snapshot)
            if len(self._latest) > self.kept:
                self._latest.pop(next(iter(self._latest)))
        return snapshot
