"""Step 5, ``edit``: the value e to add to the X-neuron's activation so that the agent does the target.

The edit is on from step ``start`` for ``duration`` steps and adds e to the neuron's activation at every
one of those steps (it never overwrites it). Its achieved change is the mean over those steps and episodes
of (edited - unedited) attributes, in the attributes' own units, which is what a target's ``delta`` asks for.

The candidates are ``locate``'s (run it first): its top neurons down the ranking, or its located set. Each is
searched by the bounded search (:mod:`xneuron_cli.method.search`: a batched grid inside the neuron's bound, on the
located sign, then regula falsi), on closed-loop runs branched from the recorded episodes' exact state at
``start`` (:class:`~xneuron_cli.method.runner.EditRunner`). The result says whether the target was reached. When
the top candidate cannot reach it, the next located candidates are tried. The chosen value is then judged on
fresh held-out episodes that did not tune it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from xneuron_cli.config import EditConfig, LocateConfig, Target, as_target, edit_timing, validated
from xneuron_cli.envs import Env
from xneuron_cli.errors import XNeuronError, setting, step_call
from xneuron_cli.method.directions import unit_activations, unit_direction, unit_index, unit_names
from xneuron_cli.method.effects import target_vector
from xneuron_cli.method.interpret import note_screened, scale_of
from xneuron_cli.method.locate import locate, ranking
from xneuron_cli.method.runner import EditRunner, heldout_seeds
from xneuron_cli.method.search import Evaluation, SearchResult, bound_of, estimate, projected_estimate, search, share
from xneuron_cli.policies import Policy
from xneuron_cli.sim.pair import open_from_store
from xneuron_cli.sim.units import Runtime, upstream_runtime
from xneuron_cli.store import Store
from xneuron_cli.store.records import (
    INTERPRET, INTERVENE, ROLLOUT, EditResult, InterveneInfo, LocatedSet, LocateInfo, RolloutInfo, edit_step, locate_step,
    manual_name,
)  # fmt: skip
from xneuron_cli.store.steps import Step, new_or_cached, run_step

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

    @property
    def neurons(self) -> list[str]:
        """The edited neurons' names (one, or a set's members)."""
        return self.name.split(",")


def neuron_candidate(store: Store, index: int, vector: np.ndarray, sign: int | None, rank: int = 1, estimator: str = "paper",
                     bound: float | None = None) -> Candidate:  # fmt: skip
    """One unit (a neuron, or a feature where the store intervened on features): its direction, its estimates in the
    units interpret used, its bound, and the sign to search (``sign``; None: the sign of its measured effect along
    the target)."""
    names = unit_names(store)
    direction = unit_direction(store, index)
    if INTERVENE not in store.root or INTERPRET not in store.root:  # a given edit on a store with no effects yet
        return Candidate(names[index], index, direction, 1, float(bound or np.inf), {}, rank, estimator)
    magnitude = InterveneInfo.read(store).magnitude
    estimates, projected = {}, 1.0
    if vector is not None:
        scaled = vector / scale_of(store)
        projected = projected_estimate(magnitude, scaled, store.read(INTERPRET, "effect")[index])
        estimates = {"paper": estimate(magnitude, scaled, float(store.read(INTERPRET, "impact")[index])), "projected": projected}
    if sign is None:
        sign = -1 if projected < 0 else 1
    if "paper" in estimates:
        estimates["paper"] *= sign
    # the bound on |e v| in activation space, whatever the unit's length: i / |v| in its own scale (1 for a neuron)
    limit = float(bound) if bound else bound_of(magnitude / float(np.linalg.norm(direction)), unit_activations(store, index))
    return Candidate(names[index], index, direction, int(sign), limit, estimates, rank, estimator)


def set_direction(n: int, magnitude: float, located: LocatedSet) -> np.ndarray:
    """A located set's edit per unit of its scale λ: ê_n = i c_n on its members (the set's linear estimate)."""
    direction = np.zeros(n)
    for j, coefficient in zip(located.index, located.coefficient):
        direction[j] = magnitude * coefficient
    return direction


def set_candidate(store: Store, located: LocatedSet, bound: float | None = None) -> Candidate:
    """A located set, edited together: e_n = λ · i · c_n, λ searched from the linear estimate λ = 1; λ's bound
    keeps every member inside its own neuron's bound."""
    magnitude = InterveneInfo.read(store).magnitude
    rollout = store.group(ROLLOUT)
    names = RolloutInfo.of(rollout).neuron_names
    direction = set_direction(len(names), magnitude, located)
    limits = []
    for j in located.index:
        own = float(bound) if bound else bound_of(magnitude, store.read(ROLLOUT, "activations")[:, :, j])
        limits.append(own / abs(direction[j]) if direction[j] else np.inf)
    name = ",".join(names[j] for j in located.index)
    return Candidate(name, located.index[0], direction, 1, float(min(limits)), {"paper": 1.0, "projected": 1.0})


# -- the step ----------------------------------------------------------------------------------------------


def resolved(config: EditConfig, info: RolloutInfo, episodes: int) -> EditConfig:
    """``config`` with ``start``, ``duration`` and ``episodes`` made numbers (:func:`~xneuron_cli.config.edit_timing`
    against the rollout's ``episodes``), as the store keeps them."""
    start, duration, wanted = edit_timing(config.start, config.duration, config.episodes, info.steps, episodes)
    if start + duration > info.steps:
        raise XNeuronError(f"{setting('start', start)} + {setting('duration', duration)} runs past the {info.steps}-step episodes; shorten them")
    return validated(EditConfig, **{**config.model_dump(), "start": start, "duration": duration, "episodes": wanted})


def edit(store: Store, target: Target | str | None, config: EditConfig | None = None, runtime: Runtime | None = None) -> EditResult:
    """Find (or apply) an edit into ``store/edit/<name>``. Returns the result (``ran`` set).

    ``target`` is a Target, a target file or a bundled target's name. With ``config.neuron`` and ``config.value`` the
    given edit is applied (``target`` may be None); with a neuron alone its value is searched for ``target``; otherwise
    the candidates are the ones ``locate`` found for ``target``, located first (locate's defaults, ``top`` =
    ``config.candidates``) where it has not been.
    """
    config, rt, target = config or EditConfig(), runtime or Runtime(), as_target(target)
    rollout = store.group(ROLLOUT)
    info = RolloutInfo.of(rollout)
    if target is None and (config.neuron is None or config.value is None):
        raise XNeuronError(f"edit needs {setting('target', 'FILE')}, or both {setting('neuron', 'L:i')} and {setting('value', 'E')} to apply a given edit")
    vector = target_vector(target, info.attribute_names, info.env) if target else None
    lengths = rollout["length"][:]
    config = resolved(config, info, len(lengths))
    if config.neuron is not None:
        unit_index(store, config.neuron)  # a one-line error for a unit the store does not have
    usable = [s for s in range(len(lengths)) if lengths[s] >= config.start + config.duration]
    if not usable:
        raise XNeuronError(f"no recorded episode lasts {config.start + config.duration} steps; use an earlier {setting('start')} or shorter {setting('duration')}")
    if target is not None and config.neuron is None and not store.has(locate_step(target.name)):
        locate(store, target, LocateConfig(top=config.candidates), upstream_runtime(rt))
        store.notes.append(f"located {target.name} first, with locate's defaults (top {config.candidates})")
    step = edit_step(target.name if target else manual_name(config.neuron))
    upstream = store.root[INTERVENE].attrs["config"] if INTERVENE in store.root else None
    tried_candidates = candidates(store, target, vector, config)

    def compute(group, status: str) -> dict:
        env, pol = open_from_store(store, rt.policy)
        try:
            result, runner, chosen = _edit_with(store, env, pol, tried_candidates, vector, usable[: config.episodes], config,
                                                rt.progress, target)  # fmt: skip
            edited, baseline, before, after = runner.context(chosen.value)
        finally:
            env.close()
        result = result.with_context(before, after, *after_window(edited, baseline, before + config.duration, info.attribute_names))
        store.array(group, "trace_edited", chosen.traces.shape, chosen.traces.shape, "float64", np.nan)[...] = chosen.traces
        trace_baseline = runner.baselines[:, : config.duration]
        store.array(group, "trace_baseline", trace_baseline.shape, trace_baseline.shape, "float64", np.nan)[...] = trace_baseline
        for name, values in (("context_edited", edited), ("context_baseline", baseline)):
            store.array(group, name, values.shape, values.shape, "float64", np.nan)[...] = values
        return {"result": result.to_json()}

    ran = run_step(store, Step(step, {**config.stored(target), "intervene": upstream}, compute), rt.force)
    if config.neuron is None:
        note_screened(store)
    return EditResult.of(store.group(step)).as_ran(new_or_cached(ran))  # the stored (JSON) values


def after_window(edited: np.ndarray, baseline: np.ndarray, off: int, names: list[str]) -> tuple[dict | None, dict | None]:
    """Each attribute's change (edited - unedited) over the steps from ``off``, when the edit is off again: its mean,
    and the largest (signed) of its per-step means over episodes; None where no step follows the edit."""
    change = edited[:, off:] - baseline[:, off:]
    if change.shape[1] == 0:
        return None, None
    per_step = np.nanmean(change, axis=0)  # (steps, M)
    peak = per_step[np.nanargmax(np.abs(np.nan_to_num(per_step)), axis=0), np.arange(per_step.shape[1])]
    mean = np.nanmean(change, axis=(0, 1))
    return dict(zip(names, map(float, mean))), dict(zip(names, map(float, peak)))


def candidates(store: Store, target: Target | None, vector, config: EditConfig) -> list[Candidate]:
    """What ``edit`` tries, in order: the given neuron, or ``locate``'s set, or its top ``config.candidates`` neurons
    (a one-line error naming ``locate`` where the target has not been located)."""
    if config.neuron is not None:
        index = unit_index(store, config.neuron)
        return [neuron_candidate(store, index, vector, None, 1, config.estimator, config.bound)]
    if not store.has(locate_step(target.name)):
        raise XNeuronError(
            f"{store.path} has no locate/{target.name} yet: edit searches the located candidates; run "
            f"`{step_call('locate', store=store.path, target='...')}` first (`{step_call('edit', rest='...')}` runs it for you)"
        )
    located = LocateInfo.read(store, target.name)
    if located.set:
        return [set_candidate(store, located.set, config.bound)]
    ranked = ranking(store, target.name, config.candidates)["candidates"]
    return [neuron_candidate(store, c["index"], vector, c.get("sign", 1), rank, config.estimator, config.bound)
            for rank, c in enumerate(ranked, start=1)]  # fmt: skip


def _edit_with(store: Store, env: Env, pol: Policy, cands: list[Candidate], vector, episodes: list[int], config: EditConfig,
               progress, target: Target | None) -> tuple[EditResult, EditRunner, Evaluation]:  # fmt: skip
    """Search (or apply) each candidate down the ranking until one reaches the target; judge it on held-out episodes."""
    rollout = store.group(ROLLOUT)
    info = RolloutInfo.of(rollout)
    attrs, names, value = info.attribute_names, info.neuron_names, config.value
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
    seeds = heldout_seeds(info.seed, 4 * config.heldout, exclude)
    judged, used = EditRunner.fresh(env, pol, seeds, config.start, config.duration, cand.direction, config.heldout)
    held = judged(best.value) if used else None
    change = lambda ev: dict(zip(attrs, ev.change))  # noqa: E731
    result = EditResult(
        target=target.name if target else None,
        status=outcome.status,
        neuron=cand.name,
        index=cand.index,
        rank=cand.rank,
        sign=cand.sign,
        bound=cand.bound,
        estimate=None if value is not None else cand.estimate,
        estimator=cand.estimator,
        estimates=cand.estimates,
        value=best.value,
        iterations=0 if value is not None else outcome.rounds,
        evaluations=0 if value is not None else len(outcome.history),
        share=outcome.extra["share"],
        target_change=dict(zip(attrs, vector)) if vector is not None else None,
        achieved_change=change(best),
        steady_change=dict(zip(attrs, best.steady)),
        start=config.start,
        duration=config.duration,
        episodes=len(runner.snapshots),
        ended_during_edit=best.ended,
        failed_during_edit=best.failed,
        heldout_episodes=len(used),
        heldout_seeds=used,
        heldout_share=share(held.change, vector) if held is not None and vector is not None else None,
        heldout_change=change(held) if held is not None else None,
        heldout_steady_change=dict(zip(attrs, held.steady)) if held is not None else None,
        heldout_ended=held.failed if held is not None else None,
        tried=tried,
        history=[{"value": h.value, "change": change(h), "failed": h.failed} for h in outcome.history],
        edits={names[n]: best.value * float(cand.direction[n]) for n in np.flatnonzero(cand.direction)},
    )
    return result, runner, best
