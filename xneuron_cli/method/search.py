"""The edit value's search: the linear-response estimates, the bound, and the bounded search of docs/method.md ("Edit").

The search cannot run away: e stays inside a bound derived from the neuron's own activations and the intervention
magnitude, on the sign ``locate`` matched. A geometric grid of values inside the bound is evaluated at once (one
batch); the smallest value whose change reaches the target, or the bracket where the share of the target first
crosses 1, is refined by regula falsi (bisection where the bracket ends in a failure). The secant search of earlier
versions is kept as ``evaluate``'s labelled variant row.
"""

from __future__ import annotations

from collections.abc import Callable, Generator, Sequence
from dataclasses import dataclass, field

import numpy as np

from xneuron_cli.sim.units import Progress

#: The bound is this many times the larger of the intervention magnitude and the neuron's 99th-percentile |h_n|.
BOUND_FACTOR = 10.0
#: Values of the first, batched round: BOUND x 2^-(GRID_POINTS-1) ... BOUND.
GRID_POINTS = 8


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
    """One edit value evaluated on every episode of a runner (:class:`~xneuron_cli.method.runner.EditRunner`)."""

    value: float
    change: np.ndarray  # (M,) mean change over the edit window and episodes
    traces: np.ndarray  # (E, duration, M) edited attributes
    ended: int  # evaluation episodes the env ended during the edit
    steady: np.ndarray | None = None  # (M,) mean change over the second half of the window
    failed: int = 0  # evaluation episodes that failed (crash, fall) during the edit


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
    return drive(secant_searcher(target, start_value, max_iterations, tolerance), lambda values: [evaluate(v) for v in values])


def secant_search(target: np.ndarray, start_value: float, max_iterations: int,
                  tolerance: float) -> Generator[list[float], list[Evaluation], SearchResult]:  # fmt: skip
    """:func:`secant_searcher` ending in a :class:`SearchResult` (reached: the best value's share is within
    ``tolerance`` of 1), so that it runs in :func:`drive_many` as :func:`searcher` does."""
    history = yield from secant_searcher(target, start_value, max_iterations, tolerance)
    best = best_of(history, target)
    status = "reached" if abs(share(best.change, target) - 1.0) <= tolerance else "not_reached"
    return _result(status, best, history, len(history), None, target)


def secant_searcher(target: np.ndarray, start_value: float, max_iterations: int,
                    tolerance: float) -> Generator[list[float], list[Evaluation], list[Evaluation]]:  # fmt: skip
    """:func:`fine_tune` as a generator, one value per round, so that several run in lockstep (:func:`drive_many`)."""
    history: list[Evaluation] = []
    value = start_value
    for _ in range(max_iterations):
        (evaluation,) = yield [value]
        history.append(evaluation)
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
