"""Step 5, ``edit``: the value e to add to the X-neuron's activation so that the agent does the target.

The edit is on from step ``start`` for ``duration`` steps and adds e to the neuron's activation at every
one of those steps (it never overwrites it). Its achieved change is the mean over those steps and episodes
of (edited - unedited) attributes, in the attributes' own units, which is what a target's ``delta`` asks for.

The search cannot run away (docs/method.md, "Edit"): e stays inside a bound derived from the neuron's own
activations and the intervention magnitude, on the sign ``locate`` matched. A geometric grid of values
inside the bound is evaluated at once (values x episodes as one lockstep batch of closed-loop runs,
branched from the recorded episodes' exact state at ``start``); the smallest value whose change reaches
the target, or the bracket where the share of the target first crosses 1, is refined by regula falsi
(bisection where the bracket ends in a failure). The result says whether the target was reached. When the
top candidate cannot reach it, the next located candidates are tried. The chosen value is then judged on
fresh held-out episodes that did not tune it.
"""

from __future__ import annotations

from collections.abc import Callable, Generator, Sequence
from dataclasses import dataclass, field

import numpy as np

from xneuron_cli.config import EditConfig, Target, validated
from xneuron_cli.envs import Env
from xneuron_cli.envs.base import attribute_change
from xneuron_cli.errors import XNeuronError
from xneuron_cli.interpret import scale_of
from xneuron_cli.intervene import branch, branches, moment_snapshot
from xneuron_cli.locate import locate, ranking, target_vector
from xneuron_cli.neurons import flat_index
from xneuron_cli.policies import Policy
from xneuron_cli.session import Progress, open_from_store
from xneuron_cli.store import Store, to_jsonable

DEFAULT_DURATION = 10
DEFAULT_CANDIDATES = 3
DEFAULT_HELDOUT = 4
#: Tuning episodes: up to this many of the rollout's (a 10-step edit's effect on a walker varies a lot from one
#: episode to the next: measured per-episode shares of -0.5 to 3.3 around a mean of 1 on ant-forward's turn).
DEFAULT_EPISODES = 8
DEFAULT_ITERATIONS = 8
#: The bound is this many times the larger of the intervention magnitude and the neuron's 99th-percentile |h_n|.
BOUND_FACTOR = 10.0
#: Values of the first, batched round: BOUND x 2^-(GRID_POINTS-1) ... BOUND.
GRID_POINTS = 8
#: Steps of context kept before and after the edit window for plots: 2 x duration, at least 10, at most 30.
CONTEXT_MIN, CONTEXT_MAX = 10, 30
#: Entropy that keeps held-out episode seeds apart from the rollout's (``SeedSequence([seed, s])``).
HELDOUT_STREAM = 0x48454C44  # "HELD"


def estimate(magnitude: float, target: np.ndarray, impact_n: float) -> float:
    """The paper's linear-response estimate ê = i · ||delta_target||_2 / I_n."""
    return float(magnitude * np.linalg.norm(target) / impact_n)


def projected_estimate(magnitude: float, target: np.ndarray, effect_n: np.ndarray) -> float:
    """ê_p = i · ||delta_target||^2 / <I_n,., delta_target>: the linear response's value along the target only
    (signed: negative for a neuron whose effect points away from the target; inf for one orthogonal to it)."""
    along = float(effect_n @ target)
    return float(magnitude * (target @ target) / along) if along else float("inf")


ESTIMATORS = ("paper", "projected")


def bound_of(magnitude: float, activations: np.ndarray) -> float:
    """The largest |e| the search may use on a neuron: ``BOUND_FACTOR`` x max(i, q99 |h_n|) (docs/method.md).

    i is already ten times the mean |activation|; a neuron whose own activations run larger (ReLU) gets
    room in its own units. Ten of those keeps every value the paper's estimate gives on its suites, and
    keeps out the thousands an unbounded secant ran to on tanh neurons living in [-1, 1].
    """
    own = float(np.nanpercentile(np.abs(activations), 99)) if np.isfinite(activations).any() else 0.0
    return BOUND_FACTOR * max(float(magnitude), own)


def share(change: np.ndarray, target: np.ndarray) -> float:
    """The share of the target achieved along its direction: <change, target> / ||target||^2."""
    return float(change @ target / (target @ target))


@dataclass
class Evaluation:
    value: float
    change: np.ndarray  # (M,) mean change over the edit window and episodes
    traces: np.ndarray  # (E, duration, M) edited attributes
    ended: int  # evaluation episodes the env ended during the edit
    steady: np.ndarray | None = None  # (M,) mean change over the second half of the window
    failed: int = 0  # evaluation episodes that failed (crash, fall) during the edit


class EditRunner:
    """Closed-loop edited runs of fixed episodes, each branched from its snapshot at the edit's start.

    ``direction`` (N,) is the change per unit of edit value (one-hot for one neuron, ê_n for a set); every
    call may give its own per value instead. With ``base`` (N,) set, value u overwrites the directed neurons
    with ``base + u · direction`` (Policy Dissection's edit) instead of adding ``u · direction``.
    ``baselines`` (E, H, M) are the unedited attributes over H >= ``duration`` steps from the start: the
    changes are taken against their first ``duration`` steps, judging may look at all H.
    """

    def __init__(self, env: Env, policy: Policy, snapshots: list[tuple], baselines: np.ndarray, start: int, duration: int,
                 direction: np.ndarray, base: np.ndarray | None = None, batched: bool = True) -> None:  # fmt: skip
        self.env, self.policy, self.snapshots, self.baselines = env, policy, snapshots, baselines
        self.start, self.duration, self.base, self.batched = start, duration, base, batched
        self.direction = np.asarray(direction, np.float64)
        self.episodes: list[int] = []  # the rollout episodes, for runners made from a rollout
        self.rollout = None
        self.evaluations = 0  # closed-loop evaluations run (one value on every episode)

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
            batch = [(int(s), snap) for s in _take(pending, wanted - len(used)) if (snap := _run_to(env, policy, int(s), start))]
            if not batch:
                break
            trial = cls(env, policy, [snap for _, snap in batch], np.zeros((len(batch), steps, m)), start, duration, direction, **kwargs)
            failed = np.zeros((len(batch), steps), bool)
            unedited, ended = trial._branches(np.zeros(len(batch)), range(len(batch)), steps, failed, unedited=True)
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

    def _branches(self, values: np.ndarray, episodes: Sequence[int], steps: int, failed: np.ndarray, unedited: bool = False,
                  directions: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """Branch ``values[k]`` from ``snapshots[episodes[k]]`` for ``steps`` steps, the edit on for ``duration``:
        one lockstep batch where the env has lockstep branches (and ``batched``), else one branch at a time.
        Returns the attributes ``(K, steps, M)`` and whether the env ended each branch ``(K,)``."""
        offsets, overwrite = self._rows(np.asarray(values, np.float64), directions, unedited)
        snaps = [self.snapshots[e] for e in episodes]
        on, ended = min(self.duration, steps), np.zeros(len(snaps), bool)
        if self.batched and self.env.lockstep:
            return branches(self.env, self.policy, snaps, offsets, steps, on, overwrite, failed, ended), ended
        out = np.empty((len(snaps), steps, len(self.env.attribute_names)))
        for k, snap in enumerate(snaps):
            add = None if offsets is None else offsets[k]
            write = None if overwrite is None else overwrite[k]
            out[k], ended[k] = branch(self.env, self.policy, snap, add, steps, True, on, write, failed[k])
        return out, ended

    def run_many(self, values: Sequence[float], directions: np.ndarray | None = None, steps: int | None = None) -> tuple:
        """Every value (with its own direction, if given) on every episode for ``steps`` steps (default: the
        edit's), the edit on for ``duration``, as one batch: attributes ``(K, E, steps, M)``, failures
        ``(K, E, steps)``, ended ``(K, E)``."""
        e_count, steps = len(self.snapshots), steps or self.duration
        rows = np.repeat(np.asarray(values, np.float64), e_count)
        per_row = None if directions is None else np.repeat(np.asarray(directions, np.float64), e_count, axis=0)
        failed = np.zeros((len(rows), steps), bool)
        traces, ended = self._branches(rows, np.tile(np.arange(e_count), len(values)), steps, failed, directions=per_row)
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


def _run_to(env: Env, policy: Policy, seed: int, start: int) -> tuple | None:
    """``(state, obs)`` at step ``start`` of the unedited episode of ``seed``; None if the env ends it before."""
    obs = env.reset(seed)
    for _ in range(start):
        action, _ = policy.act(obs)
        obs, _, done, _ = env.step(action)
        if done:
            return None
    return env.snapshot(), obs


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


# -- the search -------------------------------------------------------------------------------------------


@dataclass
class SearchResult:
    status: str  # "reached" (|share - 1| <= tolerance, no failure) or "not_reached"
    best: Evaluation
    history: list[Evaluation]
    rounds: int  # batched rounds of evaluations (the grid is one)
    bracket: tuple[float, float] | None = None
    extra: dict = field(default_factory=dict)

    @property
    def share(self) -> float:
        return self.extra["share"]


def grid(bound: float, sign: int, points: int = GRID_POINTS) -> list[float]:
    """``points`` values of one sign, geometric from bound / 2^(points-1) to the bound."""
    return [sign * bound * 2.0 ** -(points - 1 - j) for j in range(points)]


def search(evaluate_many: Callable[[list[float]], list[Evaluation]], target: np.ndarray, signs: Sequence[int], bound: float,
           tolerance: float, max_rounds: int, extra: Sequence[float] = (), failure_ok: bool = False,
           progress: Progress | None = None) -> SearchResult:  # fmt: skip
    """Bracket, then refine, the smallest |e| <= ``bound`` on each sign of ``signs`` whose share of the target is 1
    (:func:`searcher` says how); ``evaluate_many`` evaluates a list of values at once."""
    return drive(searcher(target, signs, bound, tolerance, max_rounds, extra, failure_ok), evaluate_many, progress)


def drive(steps: Generator, evaluate_many: Callable[[list[float]], list[Evaluation]], progress: Progress | None = None):
    """Run a :func:`searcher`: evaluate each round's values, send the evaluations back, return its result."""
    try:
        values = next(steps)
        while True:
            evaluations = evaluate_many(values)
            if progress:
                progress(1)
            values = steps.send(evaluations)
    except StopIteration as stop:
        return stop.value


def drive_many(searches: list[Generator], evaluate_rows: Callable[[list[tuple[int, float]]], list[Evaluation]]) -> list:
    """Run several searchers in lockstep: each round, every unfinished one's values go out as one batch of
    ``(searcher index, value)`` rows (``evaluate_rows`` evaluates them all at once); their results, in order."""
    results: list = [None] * len(searches)
    pending: dict[int, list[float]] = {}
    for k, steps in enumerate(searches):
        try:
            pending[k] = next(steps)
        except StopIteration as stop:
            results[k] = stop.value
    while pending:
        rows = [(k, v) for k, values in pending.items() for v in values]
        evaluations = evaluate_rows(rows)
        offset, done = 0, {}
        for k, values in pending.items():
            answer = evaluations[offset : offset + len(values)]
            offset += len(values)
            try:
                done[k] = searches[k].send(answer)
            except StopIteration as stop:
                results[k] = stop.value
                done[k] = None
        pending = {k: v for k, v in done.items() if v is not None}
    return results


def searcher(target: np.ndarray, signs: Sequence[int], bound: float, tolerance: float, max_rounds: int,
             extra: Sequence[float] = (), failure_ok: bool = False) -> Generator[list[float], list[Evaluation], SearchResult]:  # fmt: skip
    """The bounded search as a generator: it yields each round's values and is sent their evaluations.

    Round 1 is the grid of every sign (and the ``extra`` values inside the bound, e.g. the estimate), one
    batch. On each sign, scanning outwards from e = 0 (share 0): the first value within ``tolerance`` of
    share 1 reaches the target; otherwise the first that overshoots (share > 1) or fails (the agent crashed
    or fell, unless ``failure_ok``) closes a bracket with the value before it. The bracket of the sign with
    the smaller values is refined by regula falsi (bisection where it ends in a failure), one value per
    round, until a value reaches the target or ``max_rounds`` are spent. With no crossing on the grid, the
    highest point where the share falls again (a peak that may cross 1 between grid values) is searched.
    Not reached: the valid value whose share is nearest 1 is returned, with ``status`` not_reached.
    """
    values = [v for s in signs for v in grid(bound, s)]
    values += [float(v) for v in extra if np.isfinite(v) and 0 < abs(v) <= bound and np.sign(v) in signs and v not in values]
    history = list((yield sorted(values, key=abs)))
    rounds = 1
    ok = lambda ev: failure_ok or ev.failed == 0  # noqa: E731
    reached = lambda ev: ok(ev) and abs(share(ev.change, target) - 1.0) <= tolerance  # noqa: E731

    def scan(sign: int) -> tuple[Evaluation | None, tuple | None, tuple | None]:
        """The first value that reaches; else the first bracket that crosses share 1 (an overshoot or a
        failure); and the highest drop (share falling from >= 0.5 to less: a peak that may cross 1)."""
        prev, drop = None, None
        for ev in sorted((h for h in history if np.sign(h.value) == sign), key=lambda h: abs(h.value)):
            if reached(ev):
                return ev, None, drop
            if not ok(ev) or share(ev.change, target) > 1.0:
                return None, (prev, ev, "cross"), drop
            if prev is not None and 0.5 <= share(prev.change, target) and share(ev.change, target) < share(prev.change, target):
                if drop is None or share(prev.change, target) > share(drop[0].change, target):
                    drop = (prev, ev, "peak")
            prev = ev
        return None, None, drop

    scans = {s: scan(s) for s in signs}
    hits = [hit for hit, _, _ in scans.values() if hit is not None]
    if hits:
        return _result("reached", min(hits, key=lambda h: abs(h.value)), history, rounds, None, target)
    brackets = [b for _, b, _ in scans.values() if b is not None] or [d for _, _, d in scans.values() if d is not None]
    if not brackets:
        return _result("not_reached", _nearest(history, target, ok), history, rounds, None, target)
    lo, hi, kind = min(brackets, key=lambda b: abs(b[1].value))
    while rounds < max_rounds:
        value = _inside(lo, hi, target, ok) if kind == "cross" else _midpoint(lo, hi)
        if value is None:
            break
        ev = (yield [value])[0]
        history.append(ev)
        rounds += 1
        if reached(ev):
            return _result("reached", ev, history, rounds, (_value(lo), hi.value), target)
        over = not ok(ev) or share(ev.change, target) > 1.0
        if kind == "peak" and not over:  # climbing towards the peak: keep the side that still rises
            if share(ev.change, target) > share(lo.change, target):
                lo = ev
            else:
                hi = ev
            continue
        kind = "cross"
        if over:
            hi = ev
        else:
            lo = ev
    return _result("not_reached", _nearest(history, target, ok, limit=abs(hi.value)), history, rounds, (_value(lo), hi.value), target)


def _midpoint(lo: Evaluation, hi: Evaluation) -> float | None:
    a, b = lo.value, hi.value
    return None if abs(b - a) <= 1e-6 * max(abs(b), 1e-12) else 0.5 * (a + b)


def _value(ev: Evaluation | None) -> float:
    return 0.0 if ev is None else ev.value


def _inside(lo: Evaluation | None, hi: Evaluation, target: np.ndarray, ok: Callable) -> float | None:
    """The next value inside the bracket (lo: share < 1 or e = 0; hi: overshoot or failure): regula falsi
    where both ends are valid, kept at least a tenth of the bracket from either end; else the midpoint."""
    a, b = _value(lo), hi.value
    if abs(b - a) <= 1e-6 * max(abs(b), 1e-12):
        return None
    s_a = 0.0 if lo is None else share(lo.change, target)
    if ok(hi):
        s_b = share(hi.change, target)
        t = (1.0 - s_a) / (s_b - s_a) if s_b != s_a else 0.5
        t = float(np.clip(t, 0.1, 0.9))
    else:
        t = 0.5
    return a + t * (b - a)


def _nearest(history: list[Evaluation], target: np.ndarray, ok: Callable, limit: float = np.inf) -> Evaluation:
    """The evaluation (valid, |e| <= limit, where there is one) whose share is nearest 1."""
    pool = [h for h in history if ok(h) and abs(h.value) <= limit] or [h for h in history if ok(h)] or history
    return min(pool, key=lambda ev: (abs(share(ev.change, target) - 1.0), abs(ev.value)))


def _result(status: str, best: Evaluation, history: list[Evaluation], rounds: int, bracket, target: np.ndarray) -> SearchResult:
    return SearchResult(status, best, history, rounds, bracket, {"share": share(best.change, target)})


# -- the secant search of earlier versions (a labelled variant in ``evaluate``) ---------------------------


def fine_tune(
    evaluate: Callable[[float], Evaluation], target: np.ndarray, start_value: float, max_iterations: int, tolerance: float
) -> list[Evaluation]:
    """The unbounded secant search xneuron used before the bounded one: kept as ``evaluate``'s variant row.

    From ê, each step solves share(e) = 1 on the secant through the last two evaluations (a proportional
    step, e / share, at the first), so a closed loop that answers the other way flips the sign of e. A step
    grows e at most fourfold; a value that achieves nothing is doubled. Stops when |share - 1| <= tolerance
    or the budget is spent.
    """
    history: list[Evaluation] = []
    value = start_value
    for _ in range(max_iterations):
        history.append(evaluate(value))
        if abs(share(history[-1].change, target) - 1.0) <= tolerance:
            break
        value = _next_value(history, target)
        if any(np.isclose(value, h.value, rtol=1e-6, atol=0.0) for h in history):
            break
    return history


def _next_value(history: list[Evaluation], target: np.ndarray) -> float:
    value, now = history[-1].value, share(history[-1].change, target)
    proposal = value / now if abs(now) > 0.05 else value * 2.0
    if len(history) >= 2:
        before = share(history[-2].change, target)
        if abs(now - before) > 1e-9:
            proposal = value + (1.0 - now) * (value - history[-2].value) / (now - before)
    limit = 4.0 * max(abs(h.value) for h in history)
    return float(np.clip(proposal, -limit, limit))


def best_of(history: list[Evaluation], target: np.ndarray) -> Evaluation:
    """The evaluation whose achieved share of the target is nearest 1 (the secant search's pick)."""
    return min(history, key=lambda ev: abs(share(ev.change, target) - 1.0))


# -- one candidate: what to edit, how far, which way ---------------------------------------------------------


@dataclass
class Candidate:
    """A located edit: the neurons, the change per unit of edit value, the sign to search, its bound and estimate."""

    name: str  # "0:87", or "0:3,1:5" for a set
    index: int  # the (first) neuron's flat index
    direction: np.ndarray
    sign: int
    bound: float
    estimates: dict[str, float]
    rank: int = 1
    estimator: str = "paper"

    @property
    def estimate(self) -> float | None:
        return self.estimates.get(self.estimator)


def neuron_candidate(store: Store, index: int, vector: np.ndarray, sign: int | None, rank: int = 1, estimator: str = "paper",
                     bound: float | None = None) -> Candidate:  # fmt: skip
    """One neuron: its estimates in the units interpret used, its bound, and the sign to search (``sign``; None:
    the sign of its measured effect along the target)."""
    rollout = store.group("rollout")
    names = rollout.attrs["neuron_names"]
    direction = np.zeros(len(names))
    direction[index] = 1.0
    if "intervene" not in store.root or "interpret" not in store.root:  # a given edit on a store with no effects yet
        return Candidate(names[index], index, direction, 1, float(bound or np.inf), {}, rank, estimator)
    interp, magnitude = store.group("interpret"), float(store.group("intervene").attrs["magnitude"])
    estimates, projected = {}, 1.0
    if vector is not None:
        scaled = vector / scale_of(store)
        projected = projected_estimate(magnitude, scaled, interp["effect"][index])
        estimates = {"paper": estimate(magnitude, scaled, float(interp["impact"][index])), "projected": projected}
    if sign is None:
        sign = -1 if projected < 0 else 1
    if "paper" in estimates:
        estimates["paper"] *= sign
    activations = rollout["activations"][:, :, index]
    limit = float(bound) if bound else bound_of(magnitude, activations)
    return Candidate(names[index], index, direction, int(sign), limit, estimates, rank, estimator)


def set_candidate(store: Store, located_set: dict, bound: float | None = None) -> Candidate:
    """A located set, edited together: e_n = λ · i · c_n, λ searched from the linear estimate λ = 1; λ's bound
    keeps every member inside its own neuron's bound."""
    magnitude = float(store.group("intervene").attrs["magnitude"])
    rollout = store.group("rollout")
    direction = np.zeros(len(rollout.attrs["neuron_names"]))
    limits = []
    for member in located_set["neurons"]:
        j = member["index"]
        direction[j] = magnitude * member["coefficient"]  # ê_n = i c_n: the set's linear estimate
        own = float(bound) if bound else bound_of(magnitude, rollout["activations"][:, :, j])
        limits.append(own / abs(direction[j]) if direction[j] else np.inf)
    name = ",".join(m["neuron"] for m in located_set["neurons"])
    return Candidate(name, located_set["neurons"][0]["index"], direction, 1, float(min(limits)), {"paper": 1.0, "projected": 1.0})


# -- the step ----------------------------------------------------------------------------------------------


def edit(
    store: Store,
    target: Target | None = None,
    neuron: str | None = None,
    value: float | None = None,
    start: int | None = None,
    duration: int | str | None = None,
    episodes: int | None = None,
    max_iterations: int = DEFAULT_ITERATIONS,
    tolerance: float = 0.1,
    force: bool = False,
    policy: str | None = None,
    progress: Progress | None = None,
    bound: float | None = None,
    allow_flip: bool = False,
    candidates: int = DEFAULT_CANDIDATES,
    heldout: int = DEFAULT_HELDOUT,
    estimator: str = "paper",
) -> tuple[dict, str]:
    """Find (or apply) an edit into ``store/edit/<name>``. Returns the result and its status.

    ``duration`` may be ``"end"``: the edit stays on to the end of the recorded episodes (a sustained edit).
    """
    rollout = store.group("rollout")
    attrs = rollout.attrs["attribute_names"]
    if target is None and (neuron is None or value is None):
        raise XNeuronError("edit needs --target FILE, or both --neuron L:i and --value E to apply a given edit")
    if estimator not in ESTIMATORS:
        raise XNeuronError(f"unknown estimator {estimator!r}; use one of {', '.join(ESTIMATORS)}")
    vector = target_vector(target, attrs, rollout.attrs["config"]["env"]) if target else None
    steps = rollout.attrs["config"]["steps"]
    start = steps // 4 if start is None else start
    if duration == "end":
        duration = steps - start
    duration = min(DEFAULT_DURATION, steps - start) if duration is None else int(duration)
    if start + duration > steps:
        raise XNeuronError(f"--start {start} + --duration {duration} runs past the {steps}-step episodes; shorten them")
    if neuron is not None:
        flat_index(neuron, rollout.attrs["layer_sizes"])  # a one-line error for a neuron the policy does not have
    lengths = rollout["length"][:]
    usable = [s for s in range(len(lengths)) if lengths[s] >= start + duration]
    wanted = min(len(lengths), DEFAULT_EPISODES) if episodes is None else episodes
    if not usable:
        raise XNeuronError(f"no recorded episode lasts {start + duration} steps; use an earlier --start or shorter --duration")
    config = validated(
        EditConfig, target=target.delta if target else None, neuron=neuron or "located", value=value, start=start,
        duration=duration, episodes=wanted, max_iterations=max_iterations, tolerance=tolerance, bound=bound,
        allow_flip=allow_flip, candidates=candidates, heldout=heldout, estimator=estimator,
    )  # fmt: skip
    step = f"edit/{target.name if target else 'manual-' + neuron.replace(':', '-')}"
    upstream = store.root["intervene"].attrs["config"] if "intervene" in store.root else None
    tried_candidates = _candidates(store, target, vector, neuron, candidates, estimator, bound)  # may run locate: before begin
    with store.writing(step):
        group, status = store.begin(step, {**config.model_dump(), "intervene": upstream}, force)
        if status == "cached":
            return group.attrs["result"], status
        env, pol = open_from_store(store, policy)
        try:
            result, runner, chosen = _edit_with(store, env, pol, tried_candidates, vector, value, usable[:wanted], config, progress,
                                               target)  # fmt: skip
            edited, baseline, before, after = runner.context(chosen.value)
        finally:
            env.close()
        result["context"] = {"before": before, "after": after}
        store.array(group, "trace_edited", chosen.traces.shape, chosen.traces.shape, "float64", np.nan)[...] = chosen.traces
        trace_baseline = runner.baselines[:, : config.duration]
        store.array(group, "trace_baseline", trace_baseline.shape, trace_baseline.shape, "float64", np.nan)[...] = trace_baseline
        for name, values in (("context_edited", edited), ("context_baseline", baseline)):
            store.array(group, name, values.shape, values.shape, "float64", np.nan)[...] = values
        result = to_jsonable(result)
        store.complete(step, result=result)
    return result, "new"


def _candidates(store: Store, target: Target | None, vector, neuron: str | None, count: int, estimator: str,
                bound: float | None) -> list[Candidate]:  # fmt: skip
    """What ``edit`` tries, in order: the given neuron, or the located set, or the top ``count`` located neurons."""
    rollout = store.group("rollout")
    if neuron is not None:
        index = flat_index(neuron, rollout.attrs["layer_sizes"])
        return [neuron_candidate(store, index, vector, None, 1, estimator, bound)]
    located = ranking(store, target.name, count) if store.has(f"locate/{target.name}") else locate(store, target, top=count)[0]
    if located.get("set"):
        return [set_candidate(store, located["set"], bound)]
    return [neuron_candidate(store, c["index"], vector, c.get("sign", 1), rank, estimator, bound)
            for rank, c in enumerate(located["candidates"][:count], start=1)]  # fmt: skip


def _edit_with(store: Store, env: Env, pol: Policy, cands: list[Candidate], vector, value: float | None, episodes: list[int],
               config: EditConfig, progress, target: Target | None) -> tuple[dict, EditRunner, Evaluation]:  # fmt: skip
    """Search (or apply) each candidate down the ranking until one reaches the target; judge it on held-out episodes."""
    rollout = store.group("rollout")
    attrs, names = rollout.attrs["attribute_names"], rollout.attrs["neuron_names"]
    failure_ok = bool(target and target.success and not target.success.no_failure)
    tried, outcomes = [], []
    for cand in cands:
        runner = EditRunner.from_rollout(env, pol, rollout, episodes, config.start, config.duration, cand.direction)
        if value is not None:
            ev = runner(value)
            got = share(ev.change, vector) if vector is not None else None
            status = "applied" if got is None else "reached" if abs(got - 1.0) <= config.tolerance and not ev.failed else "not_reached"
            outcome = SearchResult(status, ev, [ev], 1, None, {"share": got})
        else:
            signs = (cand.sign, -cand.sign) if config.allow_flip else (cand.sign,)
            outcome = search(runner.evaluate, vector, signs, cand.bound, config.tolerance, config.max_iterations,
                             [cand.estimate], failure_ok, progress)  # fmt: skip
        outcomes.append((cand, runner, outcome))
        tried.append({"rank": cand.rank, "neuron": cand.name, "status": outcome.status, "value": outcome.best.value,
                      "share": outcome.extra["share"], "bound": cand.bound, "rounds": outcome.rounds,
                      "evaluations": len(outcome.history)})  # fmt: skip
        if outcome.status != "not_reached":
            break
    cand, runner, outcome = next((o for o in outcomes if o[2].status != "not_reached"), None) or min(
        outcomes, key=lambda o: (o[2].best.failed > 0, abs(o[2].extra["share"] - 1.0))
    )
    best = outcome.best
    exclude = [int(s) for s in rollout["episode_seeds"][:]]
    seeds = heldout_seeds(rollout.attrs["config"]["seed"], 4 * config.heldout, exclude)
    judged, used = EditRunner.fresh(env, pol, seeds, config.start, config.duration, cand.direction, config.heldout)
    held = judged(best.value) if used else None
    change = lambda ev: dict(zip(attrs, ev.change))  # noqa: E731
    result = {
        "target": target.name if target else None,
        "status": outcome.status,
        "neuron": cand.name,
        "index": cand.index,
        "rank": cand.rank,
        "sign": cand.sign,
        "bound": cand.bound,
        "estimate": None if value is not None else cand.estimate,
        "estimator": cand.estimator,
        "estimates": cand.estimates,
        "value": best.value,
        "iterations": 0 if value is not None else outcome.rounds,
        "evaluations": 0 if value is not None else len(outcome.history),
        "share": outcome.extra["share"],
        "target_change": dict(zip(attrs, vector)) if vector is not None else None,
        "achieved_change": change(best),
        "steady_change": dict(zip(attrs, best.steady)),
        "start": config.start,
        "duration": config.duration,
        "episodes": len(runner.snapshots),
        "ended_during_edit": best.ended,
        "failed_during_edit": best.failed,
        "heldout_episodes": len(used),
        "heldout_seeds": used,
        "heldout_share": share(held.change, vector) if held is not None and vector is not None else None,
        "heldout_change": change(held) if held is not None else None,
        "heldout_steady_change": dict(zip(attrs, held.steady)) if held is not None else None,
        "heldout_ended": held.failed if held is not None else None,
        "tried": tried,
        "history": [{"value": h.value, "change": change(h), "failed": h.failed} for h in outcome.history],
        "edits": {names[n]: best.value * float(cand.direction[n]) for n in np.flatnonzero(cand.direction)},
    }
    return result, runner, best
