"""Closed-loop edited runs: an edit held from a start step for a duration, on recorded episodes (their recorded
attributes are the unedited twins) or on fresh held-out ones, every value of a search round as one batch."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import numpy as np

from xneuron_cli.envs import Env
from xneuron_cli.envs.base import attribute_change
from xneuron_cli.method.search import Evaluation
from xneuron_cli.policies import Policy
from xneuron_cli.sim.branching import Branches, Edit, Lanes, branch, branches
from xneuron_cli.sim.snapshots import moment_snapshot, run_to, snapshot_digest

#: Steps of context kept before and after the edit window for plots: 2 x duration, at least 10, at most 30.
CONTEXT_MIN, CONTEXT_MAX = 10, 30
#: Entropy that keeps held-out episode seeds apart from the rollout's (``SeedSequence([seed, s])``).
HELDOUT_STREAM = 0x48454C44  # "HELD"


class EditRunner:
    """Closed-loop edited runs of fixed episodes, each branched from its snapshot at the edit's start.

    ``direction`` (N,) is the change per unit of edit value (one-hot for one neuron, ê_n for a set); every
    call may give its own per value instead. With ``base`` (N,) set, value u overwrites the directed neurons
    with ``base + u · direction`` (Policy Dissection's edit) instead of adding ``u · direction``.
    ``baselines`` (E, H, M) are the unedited attributes over H >= ``duration`` steps from the start: the
    changes are taken against their first ``duration`` steps, judging may look at all H.
    """

    def __init__(self, env: Env, policy: Policy, snapshots: list[tuple], baselines: np.ndarray, start: int, duration: int,
                 direction: np.ndarray, base: np.ndarray | None = None, batched: bool = True,
                 memo: dict | None = None) -> None:  # fmt: skip
        self.env, self.policy, self.snapshots, self.baselines = env, policy, snapshots, baselines
        self.start, self.duration, self.base, self.batched = start, duration, base, batched
        # memo: rows already branched, by (snapshot, edit row, steps), shared by runners of one env and policy (a
        # branch is a pure function of them: a lockstep row is what it gives alone, bit for bit)
        self.memo = memo
        self._digests: list[bytes] = []
        self.direction = np.asarray(direction, np.float64)
        self.episodes: list[int] = []  # the rollout episodes, for runners made from a rollout
        self.rollout = None
        self.evaluations = 0  # closed-loop evaluations run (one value on every episode)
        self.lanes = Lanes()  # the lockstep lanes' threads, for every batch of this runner

    @classmethod
    def from_rollout(cls, env: Env, policy: Policy, rollout, episodes: list[int], start: int, duration: int,
                     direction: np.ndarray, horizon: int | None = None, **kwargs) -> EditRunner:  # fmt: skip
        """On recorded episodes: their recorded attributes are the unedited twins (a branch with no edit replays them)."""
        snapshots = [moment_snapshot(env, rollout, s, start) for s in episodes]
        end = start + max(duration, horizon or duration)
        baselines = np.stack([rollout["attributes"][s, start:end] for s in episodes])
        runner = cls(env, policy, snapshots, baselines, start, duration, direction, **kwargs)
        runner.episodes, runner.rollout = list(episodes), rollout
        return runner

    @classmethod
    def fresh(cls, env: Env, policy: Policy, seeds: Sequence[int], start: int, duration: int, direction: np.ndarray,
              wanted: int, horizon: int | None = None, **kwargs) -> tuple[EditRunner, list[int]]:  # fmt: skip
        """On fresh episodes of ``seeds`` (held out from tuning), run unedited to ``start``: the first ``wanted``
        whose unedited run lasts ``horizon`` (default: the edit window) without failing. Returns the runner and
        the seeds it used."""
        m, steps = len(env.attribute_names), max(duration, horizon or duration)
        runner = cls(env, policy, [], np.zeros((0, steps, m)), start, duration, direction, **kwargs)
        pending, used = iter(seeds), []
        while len(used) < wanted:
            batch = [(int(s), snap) for s in _take(pending, wanted - len(used)) if (snap := run_to(env, policy, int(s), start))]
            if not batch:
                break
            trial = cls(env, policy, [snap for _, snap in batch], np.zeros((len(batch), steps, m)), start, duration, direction, **kwargs)
            unedited, failed, ended = trial._branches(np.zeros(len(batch)), range(len(batch)), steps, unedited=True)
            keep = [e for e in range(len(batch)) if not failed[e].any() and not ended[e]]
            runner.snapshots += [batch[e][1] for e in keep]
            runner.baselines = np.concatenate([runner.baselines, unedited[keep]])
            used += [batch[e][0] for e in keep]
        return runner, used

    def _rows(self, values: np.ndarray, directions: np.ndarray | None, unedited: bool = False) -> tuple:
        """The offsets and overwrites of one branch per value (``directions`` (K, N): one per value, else ours)."""
        d = np.broadcast_to(self.direction, (len(values), len(self.direction))) if directions is None else directions
        if unedited:
            return np.zeros(d.shape, np.float32), None
        if self.base is None:
            return (values[:, None] * d).astype(np.float32), None
        return None, np.where(d != 0, self.base[None] + values[:, None] * d, np.nan).astype(np.float32)

    def _branches(self, values: np.ndarray, episodes: Sequence[int], steps: int, unedited: bool = False,
                  directions: np.ndarray | None = None) -> Branches:  # fmt: skip
        """Branch ``values[k]`` from ``snapshots[episodes[k]]`` for ``steps`` steps, the edit on for ``duration``:
        one lockstep batch where the env has lockstep branches (and ``batched``), else one branch at a time.
        Returns the attributes ``(K, steps, M)``, failures ``(K, steps)`` and whether the env ended each ``(K,)``."""
        offsets, overwrite = self._rows(np.asarray(values, np.float64), directions, unedited)
        if self.memo is not None:
            return self._remembered(offsets, overwrite, episodes, steps)
        return self._run(offsets, overwrite, episodes, steps)

    def _remembered(self, offsets: np.ndarray | None, overwrite: np.ndarray | None, episodes: Sequence[int], steps: int) -> Branches:
        """:meth:`_run` for the rows ``memo`` does not hold yet (each distinct row once), the rest from it."""
        self._digests += [snapshot_digest(s) for s in self.snapshots[len(self._digests) :]]
        keys = []
        for k, e in enumerate(episodes):
            h = hashlib.sha1(self._digests[e] + np.int64([steps, min(self.duration, steps)]).tobytes())
            for rows in (offsets, overwrite):
                h.update(b"-" if rows is None else rows[k].tobytes())
            keys.append(h.digest())
        first = {key: k for k, key in reversed(list(enumerate(keys))) if key not in self.memo}
        todo = sorted(first.values())
        if todo:
            pick = lambda rows: None if rows is None else rows[todo]  # noqa: E731
            ran = self._run(pick(offsets), pick(overwrite), [episodes[k] for k in todo], steps)
            for i, k in enumerate(todo):
                self.memo[keys[k]] = (ran.attributes[i], ran.failed[i], bool(ran.ended[i]))
        got = [self.memo[key] for key in keys]
        return Branches(np.stack([g[0] for g in got]), np.stack([g[1] for g in got]), np.array([g[2] for g in got]))

    def _run(self, offsets: np.ndarray | None, overwrite: np.ndarray | None, episodes: Sequence[int], steps: int) -> Branches:
        snaps = [self.snapshots[e] for e in episodes]
        on = min(self.duration, steps)
        if self.batched and self.env.lockstep:
            return branches(self.env, self.policy, snaps, Edit(offsets, overwrite, on), steps, self.lanes)
        out = Branches(np.empty((len(snaps), steps, len(self.env.attribute_names))), np.zeros((len(snaps), steps), bool),
                       np.zeros(len(snaps), bool))  # fmt: skip
        for k, snap in enumerate(snaps):
            edit = Edit(None if offsets is None else offsets[k], None if overwrite is None else overwrite[k], on)
            out.attributes[k], out.failed[k], out.ended[k] = branch(self.env, self.policy, snap, edit, steps)
        return out

    def run_many(self, values: Sequence[float], directions: np.ndarray | None = None, steps: int | None = None) -> tuple:
        """Every value (with its own direction, if given) on every episode for ``steps`` steps (default: the
        edit's), the edit on for ``duration``, as one batch: attributes ``(K, E, steps, M)``, failures
        ``(K, E, steps)``, ended ``(K, E)``."""
        e_count, steps = len(self.snapshots), steps or self.duration
        rows = np.repeat(np.asarray(values, np.float64), e_count)
        per_row = None if directions is None else np.repeat(np.asarray(directions, np.float64), e_count, axis=0)
        traces, failed, ended = self._branches(rows, np.tile(np.arange(e_count), len(values)), steps, directions=per_row)
        k = len(values)
        return traces.reshape(k, e_count, steps, -1), failed.reshape(k, e_count, steps), ended.reshape(k, e_count)

    def evaluate(self, values: Sequence[float], directions: np.ndarray | None = None) -> list[Evaluation]:
        """Evaluate every value on every episode, as one batch of ``len(values) x E`` closed-loop runs."""
        values = [float(v) for v in values]
        traces, failed, ended = self.run_many(values, directions)
        self.evaluations += len(values)
        d, names, out = self.duration, self.env.attribute_names, []
        for k, value in enumerate(values):
            change = attribute_change(traces[k], self.baselines[:, :d], names)
            out.append(Evaluation(value, change.mean(axis=(0, 1)), traces[k], int(ended[k].sum()), change[:, d // 2 :].mean(axis=(0, 1)),
                                  int(failed[k].any(axis=1).sum())))  # fmt: skip
        return out

    def __call__(self, value: float) -> Evaluation:
        return self.evaluate([value])[0]

    def run(self, value: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """Edited attributes ``(E, steps, M)`` with the edit on for ``duration`` steps, and failures ``(E, steps)``."""
        traces, failed, _ = self.run_many([value], None, steps)
        return traces[0], failed[0]

    def context(self, value: float) -> tuple[np.ndarray, np.ndarray, int, int]:
        """Edited and unedited attributes from ``before`` steps ahead of the edit to ``after`` steps past it.

        Before the edit both are the recording; after it the edited branch runs on unedited, so a plot shows
        how the agent got back. The unedited after-part is the recording too: a branch with no edit
        replays it exactly. Returns ``(edited, baseline, before, after)``, arrays ``(E, before+D+after, M)``.
        """
        steps = self.rollout["attributes"].shape[1]
        context = int(np.clip(2 * self.duration, CONTEXT_MIN, CONTEXT_MAX))
        before, after = min(self.start, context), min(steps - self.start - self.duration, context)
        lo, hi = self.start - before, self.start + self.duration + after
        traces, _ = self.run(value, self.duration + after)
        recorded = np.stack([self.rollout["attributes"][s, lo:hi] for s in self.episodes])
        return np.concatenate([recorded[:, :before], traces], axis=1), recorded, before, after


def _take(items, count: int) -> list:
    out = []
    for item in items:
        out.append(item)
        if len(out) == count:
            break
    return out


def heldout_seeds(seed: int, count: int, exclude: Sequence[int] = ()) -> list[int]:
    """``count`` env seeds for held-out episodes, from their own stream of the run's seed, none in ``exclude``
    (the rollout's episode seeds): the same run seed always gives the same held-out episodes."""
    taken, out, k = {int(s) for s in exclude}, [], 0
    while len(out) < count:
        value = int(np.random.SeedSequence([seed, HELDOUT_STREAM, k]).generate_state(1)[0])
        k += 1
        if value not in taken:
            out.append(value)
            taken.add(value)
    return out
