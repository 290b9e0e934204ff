"""Step 5, ``edit``: the value e to add to the X-neuron's activation so that the agent does the target.

The edit is on from step ``start`` for ``duration`` steps of each evaluation episode and adds e to the
neuron's original activation at every one of those steps (it never overwrites it). Its achieved change is
the mean over those steps and episodes of (edited - unedited) attributes, in the attributes' own units,
which is what a target's ``delta`` asks for. The search starts from the paper's linear-response estimate
ê = i · ||delta_target|| / I_n (docs/method.md says why) and refines e by closed-loop edited runs, branched
from the recorded episodes' exact state at ``start``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from xneuron_cli.config import EditConfig, Target, validated
from xneuron_cli.envs import Env
from xneuron_cli.errors import XNeuronError
from xneuron_cli.interpret import scale_of
from xneuron_cli.intervene import branch, moment_snapshot
from xneuron_cli.locate import locate, ranking, target_vector
from xneuron_cli.neurons import flat_index
from xneuron_cli.policies import Policy
from xneuron_cli.session import Progress, open_from_store
from xneuron_cli.store import Store, to_jsonable

DEFAULT_DURATION = 10
#: Steps of context kept before and after the edit window for plots: 2 x duration, at least 10, at most 30.
CONTEXT_MIN, CONTEXT_MAX = 10, 30


def estimate(magnitude: float, target: np.ndarray, impact_n: float) -> float:
    """The paper's linear-response estimate ê = i · ||delta_target||_2 / I_n."""
    return float(magnitude * np.linalg.norm(target) / impact_n)


@dataclass
class Evaluation:
    value: float
    change: np.ndarray  # (M,) mean change over the edit window and episodes
    traces: np.ndarray  # (E, duration, M) edited attributes
    ended: int  # evaluation episodes the env ended during the edit


class EditRunner:
    """Evaluates an edit value on fixed recorded episodes, branching each from its snapshot at ``start``."""

    def __init__(self, env: Env, policy: Policy, rollout, episodes: list[int], start: int, duration: int, direction: np.ndarray):
        """``direction`` (N,): the offset per unit of edit value (one-hot for one neuron, ê_n for a set)."""
        self.env, self.policy, self.direction, self.duration = env, policy, np.asarray(direction, np.float64), duration
        self.rollout, self.episodes, self.start = rollout, episodes, start
        self.snapshots, baselines = [], []
        for s in episodes:
            self.snapshots.append(moment_snapshot(env, rollout, s, start))
            baselines.append(rollout["attributes"][s, start : start + duration])
        self.baselines = np.stack(baselines)

    def _offset(self, value: float) -> np.ndarray:
        return (self.direction * value).astype(np.float32)

    def __call__(self, value: float) -> Evaluation:
        offset = self._offset(value)
        traces, ended = [], 0
        for snap in self.snapshots:
            trace, was_ended = branch(self.env, self.policy, snap, offset, self.duration, every_step=True)
            ended += int(was_ended)
            traces.append(trace)
        traces_arr = np.stack(traces)
        return Evaluation(value, (traces_arr - self.baselines).mean(axis=(0, 1)), traces_arr, ended)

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
        offset, edited, baseline = self._offset(value), [], []
        for s, snap in zip(self.episodes, self.snapshots):
            recorded = self.rollout["attributes"][s, lo:hi]
            trace, _ = branch(self.env, self.policy, snap, offset, self.duration + after, True, self.duration)
            edited.append(np.concatenate([recorded[:before], trace]))
            baseline.append(recorded)
        return np.stack(edited), np.stack(baseline), before, after


def share(change: np.ndarray, target: np.ndarray) -> float:
    """The share of the target achieved along its direction: <change, target> / ||target||^2."""
    return float(change @ target / (target @ target))


def fine_tune(
    evaluate: Callable[[float], Evaluation], target: np.ndarray, start_value: float, max_iterations: int, tolerance: float
) -> list[Evaluation]:
    """Search e on the whole real line so that the achieved change reaches the target along its direction.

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
    """The evaluation whose achieved share of the target is nearest 1: the equation the search solves.

    Side effects on other attributes are reported, not traded against the target: in raw units such a
    trade would weigh m/s^2 against rad/s, and which neuron has the fewest side effects is what ``locate``
    already chose.
    """
    return min(history, key=lambda ev: abs(share(ev.change, target) - 1.0))


def edit(
    store: Store,
    target: Target | None = None,
    neuron: str | None = None,
    value: float | None = None,
    start: int | None = None,
    duration: int | None = None,
    episodes: int | None = None,
    max_iterations: int = 12,
    tolerance: float = 0.1,
    force: bool = False,
    policy: str | None = None,
    progress: Progress | None = None,
) -> tuple[dict, str]:
    """Find (or apply) an edit into ``store/edit/<name>``. Returns the result and its status."""
    rollout = store.group("rollout")
    names, attrs = rollout.attrs["neuron_names"], rollout.attrs["attribute_names"]
    if target is None and (neuron is None or value is None):
        raise XNeuronError("edit needs --target FILE, or both --neuron L:i and --value E to apply a given edit")
    vector = target_vector(target, attrs, rollout.attrs["config"]["env"]) if target else None
    sign, located_set = 1, None
    if neuron is None:
        ranked = ranking(store, target.name, 1) if store.has(f"locate/{target.name}") else locate(store, target, top=1)[0]
        neuron, sign = ranked["candidates"][0]["neuron"], ranked["candidates"][0].get("sign", 1)
        located_set = ranked.get("set")
    index = flat_index(neuron, rollout.attrs["layer_sizes"])
    direction = np.zeros(len(names))
    direction[index] = 1.0
    if located_set and located_set["neurons"]:
        magnitude = store.group("intervene").attrs["magnitude"]
        direction[index] = 0.0
        for member in located_set["neurons"]:
            direction[member["index"]] = magnitude * member["coefficient"]  # ê_n = i c_n: the set's linear estimate
        neuron, index = ",".join(m["neuron"] for m in located_set["neurons"]), located_set["neurons"][0]["index"]
    steps = rollout.attrs["config"]["steps"]
    start = steps // 4 if start is None else start
    duration = min(DEFAULT_DURATION, steps - start) if duration is None else duration
    if start + duration > steps:
        raise XNeuronError(f"--start {start} + --duration {duration} runs past the {steps}-step episodes; shorten them")
    lengths = rollout["length"][:]
    usable = [s for s in range(len(lengths)) if lengths[s] >= start + duration]
    wanted = min(len(lengths), 4) if episodes is None else episodes
    if not usable:
        raise XNeuronError(f"no recorded episode lasts {start + duration} steps; use an earlier --start or shorter --duration")
    config = validated(
        EditConfig, target=target.delta if target else None, neuron=neuron, value=value, start=start, duration=duration,
        episodes=wanted, max_iterations=max_iterations, tolerance=tolerance,
    )  # fmt: skip
    step = f"edit/{target.name if target else 'manual-' + neuron.replace(':', '-')}"
    upstream = store.root["intervene"].attrs["config"] if "intervene" in store.root else None
    with store.writing(step):
        group, status = store.begin(step, {**config.model_dump(), "intervene": upstream}, force)
        if status == "cached":
            return group.attrs["result"], status
        env, pol = open_from_store(store, policy)
        try:
            runner = EditRunner(env, pol, rollout, usable[:wanted], start, duration, direction)
            if located_set and located_set["neurons"]:
                history, guess = search_scale(runner, vector, max_iterations, tolerance, progress)
            else:
                history, guess = search_value(store, runner, vector, index, value, max_iterations, tolerance, progress, sign)
            best = best_of(history, vector) if vector is not None else history[0]
            edited, baseline, before, after = runner.context(best.value)
        finally:
            env.close()
        result = to_jsonable(
            {
                "target": target.name if target else None,
                "neuron": neuron,
                "index": index,
                "estimate": guess,
                "value": best.value,
                "iterations": 0 if value is not None else len(history),
                "target_change": dict(zip(attrs, vector)) if vector is not None else None,
                "achieved_change": dict(zip(attrs, best.change)),
                "start": start,
                "duration": duration,
                "episodes": len(runner.snapshots),
                "ended_during_edit": best.ended,
                "history": [{"value": h.value, "change": dict(zip(attrs, h.change))} for h in history],
                "edits": {names[n]: best.value * float(direction[n]) for n in np.flatnonzero(direction)},
                "context": {"before": before, "after": after},
            }
        )
        store.array(group, "trace_edited", best.traces.shape, best.traces.shape, "float64", np.nan)[...] = best.traces
        store.array(group, "trace_baseline", runner.baselines.shape, runner.baselines.shape, "float64", np.nan)[...] = runner.baselines
        for name, values in (("context_edited", edited), ("context_baseline", baseline)):
            store.array(group, name, values.shape, values.shape, "float64", np.nan)[...] = values
        store.complete(step, result=result)
    return result, "new"


def _counted(runner: EditRunner, progress) -> Callable[[float], Evaluation]:
    """The runner, advancing the progress bar once per closed-loop evaluation."""

    def evaluate(v: float) -> Evaluation:
        ev = runner(v)
        if progress:
            progress(1)
        return ev

    return evaluate


def search_scale(runner: EditRunner, vector, max_iterations: int, tolerance: float, progress) -> tuple[list[Evaluation], float]:
    """A located set is edited together: its linear estimates ê_n scaled by one common factor, from 1."""
    return fine_tune(_counted(runner, progress), vector, 1.0, max_iterations, tolerance), 1.0


def search_value(
    store: Store, runner: EditRunner, vector, index: int, value, max_iterations: int, tolerance: float, progress, sign: int = 1
) -> tuple[list[Evaluation], float | None]:
    """Evaluate a given value, or estimate ê (negative for a neuron matched to the negated target) and fine-tune.

    ê is computed in the units interpret used: the target divided by the attribute scale.
    """
    evaluate = _counted(runner, progress)
    if value is not None:
        return [evaluate(value)], None
    interp = store.group("interpret")
    scaled = vector / scale_of(store)
    guess = sign * estimate(store.group("intervene").attrs["magnitude"], scaled, float(interp["impact"][index]))
    return fine_tune(evaluate, vector, guess, max_iterations, tolerance), guess
