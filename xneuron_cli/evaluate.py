"""Step 6, ``evaluate``: the paper's comparisons, rerun on any policy (docs/evaluate.md).

A suite file names an env, a policy, a rollout, behaviours (target files with a ``success`` block) and
methods: Policy Dissection, and X-neuron with a window w and matching options. Each method gets its own
run store (``OUT/stores/<variant>``) made by the ordinary pipeline steps; then, for each behaviour, its
top candidates are fine-tuned alone with the same search budget and judged by the behaviour's criteria
on the same recorded episodes (the locating success of the paper's Table II, and its fine-tuning cost,
Fig. 6). X-neuron's edit adds to the activation; Policy Dissection's overwrites it, as that method does.
Results go to the store ``OUT/results``, one group per (method, behaviour), so a rerun is a cache hit and
a killed run resumes at the next group.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from xneuron_cli.config import Method, Success, Suite, Target, load_target, read_model
from xneuron_cli.control import CommandsFile, assign_keys
from xneuron_cli.dissect import dissect, nearest
from xneuron_cli.edit import edit as edit_step
from xneuron_cli.edit import (
    EditRunner, Evaluation, SearchResult, best_of, bound_of, drive_many, fine_tune, heldout_seeds, neuron_candidate, searcher,
    set_candidate, share,
)  # fmt: skip
from xneuron_cli.envs.base import attribute_change
from xneuron_cli.errors import XNeuronError
from xneuron_cli.interpret import attribute_scale, interpret
from xneuron_cli.intervene import DEFAULT_MAGNITUDE_FACTOR, intervene
from xneuron_cli.locate import DEFAULT_ALPHA_SHARE, locate, target_vector
from xneuron_cli.rollout import rollout
from xneuron_cli.session import Progress, open_from_store
from xneuron_cli.stats import bootstrap_difference, bootstrap_mean
from xneuron_cli.store import Store, to_jsonable


def load_suite(path: str | Path) -> tuple[Suite, list[Target]]:
    """A suite file and its behaviours, each of which must say how success is judged."""
    path = Path(path)
    shape = "with env, policy, behaviours and methods; see examples/evaluate/"
    suite = read_model(path, Suite, "suite file", "see examples/evaluate/ for the format", shape)
    names = [m.name for m in suite.methods]
    if len(set(names)) != len(names):
        raise XNeuronError(f"{path}: two methods are both named {next(n for n in names if names.count(n) > 1)!r}; name each once")
    behaviours = [load_target(path.parent / b) for b in suite.behaviours]
    SUITE_BEHAVIOURS[suite.name] = behaviours
    for b in behaviours:
        if b.success is None:
            raise XNeuronError(f"behaviour {b.name} has no success block, so evaluate cannot judge it; add one (docs/evaluate.md)")
    return suite, behaviours


# -- judging -------------------------------------------------------------------------------------------


def passes(edited: np.ndarray, baseline: np.ndarray, failed: np.ndarray, success: Success, names: list[str]) -> bool:
    """Whether one edited episode ``(steps, M)`` against its unedited twin meets every criterion."""
    steps = len(edited)
    if success.no_failure and failed[:steps].any():
        return False
    for criterion in success.criteria:
        m = names.index(criterion.attribute)
        change = attribute_change(edited[:, [m]], baseline[:, [m]], [criterion.attribute])[:, 0]
        kind, value = criterion.test
        if kind == "reach":
            ok = (np.sign(value) * change).max() >= abs(value)
        elif kind == "mean":
            ok = np.sign(value) * change.mean() >= abs(value)
        elif kind == "keep_ratio":
            ok = (edited[:, m] >= value * baseline[:, m]).all()
        else:
            ok = (np.abs(change) <= value).all()
        if not ok:
            return False
    return True


def check_criteria(success: Success, names: list[str], behaviour: str) -> None:
    unknown = [c.attribute for c in success.criteria if c.attribute not in names]
    if unknown:
        raise XNeuronError(f"behaviour {behaviour}: success criterion names unknown attribute {unknown[0]!r}; the env has {', '.join(names)}")


# -- running a method's edit ---------------------------------------------------------------------------


@dataclass
class Candidate:
    neurons: list[int]
    direction: np.ndarray  # (N,) per unit of the searched value
    sign: int = 1
    coefficients: list[tuple[int, float]] | None = None  # a located set's (index, c_n)


def _variant(method: Method) -> str:
    """The run store a method is computed on (random neurons are drawn from the w = 1 store's Eq. 5 pool)."""
    if method.kind == "dissect":
        return "dissect-faithful" if method.faithful else "dissect"
    window = 1 if method.kind == "random" else method.window
    return f"w{window}" + ("-std" if method.normalize == "std" else "")


def _located_name(behaviour: Target, method: Method) -> str:
    suffix = (".signed" if method.signed else "") + (f".k{method.neurons}" if method.neurons > 1 else "")
    return behaviour.name + suffix


def method_seeds(suite: Suite, method: Method) -> list[int]:
    """The rollout seeds a method's row runs on: all of the suite's, or its first (``seeds: first``)."""
    seeds = suite.rollout.all_seeds
    return seeds[:1] if method.seeds == "first" else seeds


def prepare(suite: Suite, out: Path, progress: Progress | None = None) -> dict[tuple[int, str], Store]:
    """Every (rollout seed, variant) store the methods need, made (or found cached) by the ordinary pipeline steps."""
    stores: dict[tuple[int, str], Store] = {}
    for method in suite.methods:
        for seed in method_seeds(suite, method):
            key = (seed, _variant(method))
            if key in stores:
                continue
            store = Store(out / "stores" / f"s{seed}" / key[1])
            r = suite.rollout
            rollout(store, suite.env, suite.policy, r.episodes, r.steps, seed=seed, env_kwargs=suite.env_kwargs)
            if method.kind == "dissect":
                dissect(store, faithful=method.faithful)
            else:
                intervene(store, window=1 if method.kind == "random" else method.window, repeats=suite.repeats, seed=seed,
                          normalize=method.normalize)  # fmt: skip
                interpret(store)
            stores[key] = store
            if progress:
                progress(1)
    return stores


def candidates(store: Store, method: Method, behaviour: Target, top: int, seed: int = 0) -> list[Candidate]:
    """The method's top candidates for the behaviour, each with its edit direction (random: every draw's, in order)."""
    roll = store.group("rollout")
    names, n = roll.attrs["attribute_names"], len(roll.attrs["neuron_names"])
    vector = target_vector(behaviour, names, roll.attrs["config"]["env"])
    if method.kind == "dissect":
        # Policy Dissection matches one attribute: the one the target asks most of, in rollout std units
        scaled = np.abs(vector) / attribute_scale(roll["attributes"][:], "std")
        m = int(np.argmax(scaled))
        order, signs = nearest(store, m, top)
        signs = signs * int(np.sign(vector[m]))
        return [Candidate([int(j)], _one_hot(n, j), int(s)) for j, s in zip(order, signs)]
    if method.kind == "random":
        return [Candidate([j], _one_hot(n, j), s) for draw in random_draws(store, method, top, seed) for j, s in draw]
    named = behaviour.model_copy(update={"name": _located_name(behaviour, method)})
    ranked, _ = locate(store, named, top=top, signed=method.signed, neurons=method.neurons)
    if method.neurons > 1:
        members = ranked["set"]["neurons"]
        magnitude = store.group("intervene").attrs["magnitude"]
        direction = np.zeros(n)
        for member in members:
            direction[member["index"]] = magnitude * member["coefficient"]
        return [Candidate([m["index"] for m in members], direction, 1, [(m["index"], m["coefficient"]) for m in members])]
    return [Candidate([c["index"]], _one_hot(n, c["index"]), c.get("sign", 1)) for c in ranked["candidates"]]


def eq5_pool(store: Store, alpha: float | None = None, beta: float = 0.1) -> np.ndarray:
    """Every neuron that passes Eq. 5 (I_n > alpha, P_n > beta, locate's defaults): the pool random draws come from."""
    interp = store.group("interpret")
    impact, pf = interp["impact"][:], interp["preference_factor"][:]
    alpha = DEFAULT_ALPHA_SHARE * float(impact.max()) if alpha is None else alpha
    return np.flatnonzero((impact > alpha) & (pf > beta))


def random_draws(store: Store, method: Method, top: int, seed: int) -> list[list[tuple[int, int]]]:
    """``method.draws`` draws of ``top`` distinct neurons, uniform over the Eq. 5 pool, each with a sign drawn
    uniformly too (a random neuron carries no sign): the same draws for every behaviour of a rollout seed."""
    pool = eq5_pool(store)
    rng = np.random.default_rng([method.random_seed, seed])
    draws = []
    for _ in range(method.draws):
        picked = rng.choice(pool, size=min(top, len(pool)), replace=False)
        signs = rng.choice([-1, 1], size=len(picked))
        draws.append([(int(j), int(s)) for j, s in zip(picked, signs)])
    return draws


def _one_hot(n: int, j: int) -> np.ndarray:
    v = np.zeros(n)
    v[int(j)] = 1.0
    return v


def _searches(store: Store, method: Method, behaviour: Target, cands: list[Candidate], suite: Suite) -> list[tuple]:
    """Each candidate's bound, start value and search (a :func:`searcher` generator; None for the secant variant)."""
    roll = store.group("rollout")
    vector = target_vector(behaviour, roll.attrs["attribute_names"], roll.attrs["config"]["env"])
    e, failure_ok = suite.edit, not behaviour.success.no_failure
    out = []
    for cand in cands:
        if method.kind == "dissect":
            magnitude = DEFAULT_MAGNITUDE_FACTOR * roll.attrs["mean_abs_activation"]
            bound = e.bound or bound_of(magnitude, roll["activations"][:, :, cand.neurons[0]])
            start = cand.sign * magnitude
        elif method.neurons > 1:
            members = [{"index": j, "coefficient": c, "neuron": str(j)} for j, c in cand.coefficients]
            located = set_candidate(store, {"neurons": members}, e.bound)
            bound, start = located.bound, 1.0
        else:
            located = neuron_candidate(store, cand.neurons[0], vector, cand.sign, bound=e.bound)
            bound, start = located.bound, located.estimate
        steps = None if method.search == "secant" else searcher(vector, (cand.sign,), bound, e.tolerance, e.max_iterations, [start], failure_ok)
        out.append((bound, start, steps))
    return out


def _tune(runner: EditRunner, cands: list[Candidate], searches: list[tuple], vector: np.ndarray, suite: Suite) -> list[SearchResult]:
    """Every candidate's search on the tuning episodes: the bounded ones in lockstep (one batch per round for all
    candidates), the secant variant one evaluation at a time, as it always ran."""
    directions = np.stack([c.direction for c in cands])
    bounded = [k for k, (_, _, steps) in enumerate(searches) if steps is not None]
    results: list[SearchResult | None] = [None] * len(cands)

    def rows(batch: list[tuple[int, float]]) -> list[Evaluation]:
        values = [v for _, v in batch]
        return runner.evaluate(values, directions[[bounded[k] for k, _ in batch]])

    for k, result in zip(bounded, drive_many([searches[k][2] for k in bounded], rows)):
        results[k] = result
    for k, (_, start, steps) in enumerate(searches):
        if steps is None:
            runner.direction = cands[k].direction
            history = fine_tune(runner, vector, start, suite.edit.max_iterations, suite.edit.tolerance)
            best = best_of(history, vector)
            status = "reached" if abs(share(best.change, vector) - 1.0) <= suite.edit.tolerance else "not_reached"
            results[k] = SearchResult(status, best, history, len(history), None, {"share": share(best.change, vector)})
    return results


def _judge(runner: EditRunner, cands: list[Candidate], values: list[float], behaviour: Target, steps: int, names: list[str]) -> list[list[bool]]:
    """Whether each candidate's edit passes the behaviour's criteria on each of the runner's episodes (one batch)."""
    if not runner.snapshots:
        return [[] for _ in cands]
    traces, failed, _ = runner.run_many(values, np.stack([c.direction for c in cands]), steps)
    base = runner.baselines[:, :steps]
    return [[passes(traces[k, e], base[e], failed[k, e], behaviour.success, names) for e in range(len(runner.snapshots))]
            for k in range(len(cands))]  # fmt: skip


def _locate_and_try(store: Store, method: Method, behaviour: Target, suite: Suite, seed: int) -> dict:
    """One (method, behaviour, rollout seed) cell: every candidate searched on the tuning episodes and judged on
    held-out episodes (fresh, never used to tune; the same for every method of this seed)."""
    roll = store.group("rollout")
    names = roll.attrs["attribute_names"]
    steps, lengths = roll.attrs["config"]["steps"], roll["length"][:]
    e = suite.edit
    judged = max(e.duration, behaviour.success.steps or e.duration)
    if e.start + judged > steps:
        raise XNeuronError(f"suite edit start {e.start} + {judged} judged steps runs past the {steps}-step episodes; shorten them")
    usable = [s for s in range(len(lengths)) if lengths[s] >= e.start + judged][: e.episodes]
    if not usable:
        raise XNeuronError(f"no recorded episode lasts {e.start + judged} steps; use an earlier edit start in the suite")
    vector = target_vector(behaviour, names, roll.attrs["config"]["env"])
    env, policy = open_from_store(store)
    try:
        zeros = np.zeros(policy.n_neurons)
        base = np.nanmean(roll["activations"][:].reshape(-1, policy.n_neurons), axis=0).astype(np.float64) if method.kind == "dissect" else None
        tuning = EditRunner.from_rollout(env, policy, roll, usable, e.start, e.duration, zeros, horizon=judged, base=base)
        exclude = [int(x) for x in roll["episode_seeds"][:]]
        held, held_seeds = EditRunner.fresh(env, policy, heldout_seeds(seed, 4 * e.heldout, exclude), e.start, e.duration, zeros,
                                            e.heldout, horizon=judged, base=base)  # fmt: skip
        cands = candidates(store, method, behaviour, suite.top, seed)
        searches = _searches(store, method, behaviour, cands, suite)
        outcomes = _tune(tuning, cands, searches, vector, suite)
        values = [o.best.value for o in outcomes]
        in_sample = _judge(tuning, cands, values, behaviour, judged, names)
        held_out = _judge(held, cands, values, behaviour, judged, names)
        held_changes = held.evaluate(values, np.stack([c.direction for c in cands])) if held.snapshots else [None] * len(cands)
        std = attribute_scale(roll["attributes"][:], "std")  # once: every candidate's side effect is in these units
    finally:
        env.close()
    unnamed = [m for m, a in enumerate(names) if a not in behaviour.delta]
    share_of = behaviour.success.episodes_share
    tried = []
    for k, (cand, outcome) in enumerate(zip(cands, outcomes)):
        best = outcome.best
        tried.append({
            "neurons": [roll.attrs["neuron_names"][j] for j in cand.neurons],
            "sign": cand.sign,
            "value": best.value,
            "mode": "set" if method.kind == "dissect" else "add",
            "base": float(base[cand.neurons[0]]) if base is not None else None,
            "bound": searches[k][0],
            "status": outcome.status,
            "iterations": outcome.rounds,
            "evaluations": len(outcome.history),
            "share": share(best.change, vector),
            "heldout_share": share(held_changes[k].change, vector) if held_changes[k] is not None else None,
            "flipped": bool(np.sign(best.value) not in (0, cand.sign)),
            "side_effect": float(np.mean(np.abs(best.change[unnamed]) / std[unnamed])) if unnamed else 0.0,
            "episodes_passed": int(sum(held_out[k])),
            "evoked": bool(held_out[k]) and bool(np.mean(held_out[k]) >= share_of),
            "evoked_tuning": bool(np.mean(in_sample[k]) >= share_of),
        })  # fmt: skip
    draws = method.draws if method.kind == "random" else 1
    per_draw = np.array([c["evoked"] for c in tried], float).reshape(draws, -1).mean(axis=1)
    return {
        "seed": seed,
        "candidates": tried,
        "success_rate": float(np.mean([c["evoked"] for c in tried])),
        "success_rate_tuning": float(np.mean([c["evoked_tuning"] for c in tried])),
        "draws": per_draw.tolist(),
        "top1_evoked": tried[0]["evoked"],
        "mean_iterations": float(np.mean([c["iterations"] for c in tried])),
        "episodes": len(usable),
        "heldout_episodes": len(held_seeds),
        "heldout_seeds": held_seeds,
    }


def evaluate_locating(
    suite: Suite, behaviours: list[Target], stores: dict[tuple[int, str], Store], results: Store, force: bool = False,
    progress: Progress | None = None,
) -> dict[str, dict[str, dict]]:  # fmt: skip
    """``{method: {behaviour: cell}}``; each (method, behaviour, seed) is one cached group of ``results``, and a
    cell pools its seeds (:func:`pool_cell`)."""
    table: dict[str, dict[str, dict]] = {}
    for method in suite.methods:
        for behaviour in behaviours:
            per_seed = []
            for seed in method_seeds(suite, method):
                store = stores[(seed, _variant(method))]
                made = store.group("rollout").attrs["config"]
                upstream = store.group("dissect" if method.kind == "dissect" else "interpret").attrs["config"]
                check_criteria(behaviour.success, store.group("rollout").attrs["attribute_names"], behaviour.name)
                step = f"locating/{method.name}/{behaviour.name}/s{seed}"
                config = {
                    "method": method.model_dump(), "behaviour": behaviour.model_dump(), "edit": suite.edit.model_dump(),
                    "top": suite.top, "rollout": made, "upstream": upstream,
                }  # fmt: skip
                with results.writing(step):
                    _, status = results.begin(step, to_jsonable(config), force)
                    if status != "cached":
                        results.complete(step, result=to_jsonable(_locate_and_try(store, method, behaviour, suite, seed)))
                per_seed.append(results.group(step).attrs["result"])
                if progress:
                    progress(1)
            table.setdefault(method.name, {})[behaviour.name] = pool_cell(per_seed)
    return table


def pool_cell(per_seed: list[dict]) -> dict:
    """A table cell from its seeds: the mean success rate over seeds and candidates with its bootstrap interval,
    the seeds' own rates, and the first seed's candidates (the ones commands are made from)."""
    groups = [[float(c["evoked"]) for c in r["candidates"]] for r in per_seed]
    successes = [c for r in per_seed for c in r["candidates"] if c["evoked"]]
    return {
        "success_rate": bootstrap_mean(groups)["mean"],
        "interval": bootstrap_mean(groups),
        "success_rate_tuning": float(np.mean([r["success_rate_tuning"] for r in per_seed])),
        "seed_rates": [r["success_rate"] for r in per_seed],
        "seeds": [r["seed"] for r in per_seed],
        "groups": groups,
        "mean_iterations": float(np.mean([c["iterations"] for r in per_seed for c in r["candidates"]])),
        "top1_evoked": float(np.mean([r["top1_evoked"] for r in per_seed])),
        "flipped_share": float(np.mean([c["flipped"] for c in successes])) if successes else 0.0,
        "candidates": per_seed[0]["candidates"],
        "episodes": per_seed[0]["episodes"],
        "heldout_episodes": per_seed[0]["heldout_episodes"],
        "heldout_seeds": per_seed[0]["heldout_seeds"],
    }


def contrasts(suite: Suite, table: dict, behaviours: list[str]) -> list[dict]:
    """X-neuron (the first X-neuron row) minus every Policy Dissection, random and secant row, per behaviour,
    paired by seed, with bootstrap intervals."""
    xs = [m for m in suite.methods if m.kind == "xneuron" and m.search == "bounded"]
    if not xs:
        return []
    x = xs[0]
    others = [m for m in suite.methods if m.kind in ("dissect", "random") or (m.kind == "xneuron" and m.search == "secant")]
    rows = []
    for other in others:
        for b in behaviours:
            a_cell, b_cell = table[x.name][b], table[other.name][b]
            common = [s for s in a_cell["seeds"] if s in b_cell["seeds"]]
            ga = [a_cell["groups"][a_cell["seeds"].index(s)] for s in common]
            gb = [b_cell["groups"][b_cell["seeds"].index(s)] for s in common]
            rows.append({"minuend": x.name, "subtrahend": other.name, "behaviour": b, "seeds": len(common)} | bootstrap_difference(ga, gb))
    return rows


# -- the whole suite -----------------------------------------------------------------------------------


def evaluate(
    suite_path: str | Path, out: str | Path, force: bool = False, progress: Progress | None = None, smoke: bool = False
) -> dict:
    """Run a suite into ``out`` (variant stores, the results store, ``results.md`` and PNG plots).

    ``smoke`` runs the same suite at the sizes of :func:`reduced`, to check quickly that every table fills.
    """
    suite, behaviours = load_suite(suite_path)
    if smoke:
        suite = reduced(suite)
    out = Path(out)
    started = time.perf_counter()
    stores = prepare(suite, out, progress)
    results = Store(out / "results")
    table = evaluate_locating(suite, behaviours, stores, results, force, progress)
    first = {variant: store for (seed, variant), store in stores.items() if seed == suite.rollout.all_seeds[0]}
    SUITE_BEHAVIOURS[suite.name] = behaviours  # the reduced suite's name too
    video = out / "img" / f"{suite.name}-course.mp4"
    control = {kind: evaluate_control(suite, kind, first, table, results, force, video) for kind in ("shared_control", "course")}
    neurons = len(next(iter(stores.values())).group("rollout").attrs["neuron_names"])
    diffs = contrasts(suite, table, [b.name for b in behaviours])
    paths = course_paths(results, control["course"]) if control["course"] else None
    images = plot_results(suite, behaviours, table, out / "img", control["shared_control"], control["course"], paths)
    seconds = time.perf_counter() - started
    text = markdown(suite, behaviours, table, neurons, images, out, diffs) + control_markdown(suite, control)
    videos = [video] if control["course"] and video.exists() and (suite.course or {}).get("video") else []
    for v in videos:
        text += f"A course episode of {suite.course['video']}, filmed: [{v.name}]({v.relative_to(out).as_posix()}).\n"
    (out / "results.md").write_text(text)
    summary = {"suite": suite.name, "neurons": neurons, "locating": table, "contrasts": diffs, "images": [str(p) for p in images],
               "videos": [str(v) for v in videos], "out": str(out), "seconds": round(seconds, 1)}  # fmt: skip
    return to_jsonable(summary | {k: v for k, v in control.items() if v is not None})


def reduced(suite: Suite) -> Suite:
    """The suite at smoke-test sizes: 2 short episodes, 1 moment each, 2 candidates on 1 episode judged on 1
    held-out one, 4 search rounds, 2 rollout seeds (so every interval fills); shared control at densities 0 and 6
    and the course, 1 episode of 150 steps each."""
    steps = min(suite.rollout.steps, 100)
    edit = suite.edit.model_copy(
        update={"start": min(suite.edit.start, steps // 2), "episodes": 1, "heldout": 1, "max_iterations": min(suite.edit.max_iterations, 4)}
    )
    seeds = suite.rollout.all_seeds[:2]
    rollout_ = suite.rollout.model_copy(update={"episodes": min(suite.rollout.episodes, 2), "steps": steps, "seeds": seeds})
    methods = [m.model_copy(update={"draws": min(m.draws, 2)}) for m in suite.methods]
    control = {}
    if suite.shared_control:
        control["shared_control"] = suite.shared_control | {"densities": [0, 6], "episodes": 1, "max_steps": 150}
    if suite.course:
        control["course"] = suite.course | {"episodes": 1, "max_steps": 150}
    sizes = {"name": suite.name + "-smoke", "rollout": rollout_, "repeats": 1, "top": min(suite.top, 2), "edit": edit, "methods": methods}
    return suite.model_copy(update=sizes | control)


def check_filled(summary: dict) -> None:
    """Refuse a summary with an empty cell: every method needs a result for every behaviour, with candidates and
    an interval, and every contrast its interval."""
    table = summary["locating"]
    behaviours = set().union(*(row.keys() for row in table.values()))
    for method, row in table.items():
        for b in behaviours:
            cell = row.get(b)
            filled = cell and cell["candidates"] and all(np.isfinite(cell[k]) for k in ("success_rate", "mean_iterations", "flipped_share"))
            if not filled or not all(np.isfinite(cell["interval"][k]) for k in ("low", "high")):
                raise XNeuronError(f"suite {summary['suite']}: the table has no result for {method} on {b}; rerun it with --force")
    for row in summary.get("contrasts", []):
        if not all(np.isfinite(row[k]) for k in ("mean", "low", "high")):
            raise XNeuronError(f"suite {summary['suite']}: the contrast {row['minuend']} - {row['subtrahend']} on {row['behaviour']} is empty")
    for kind, keys in (("shared_control", DRIVE_KEYS), ("course", COURSE_KEYS)):
        rows = summary.get(kind)
        if rows is not None and (not rows or any(r.get(k) is None for r in rows for k in keys)):
            raise XNeuronError(f"suite {summary['suite']}: the {kind} table has an empty cell; rerun it with --force")


#: The cells of the shared-control and course tables that every row must fill (time_s may be empty:
#: no episode reached the destination).
DRIVE_KEYS = ("density", "method", "success_rate", "total_cost", "reward", "commands")
COURSE_KEYS = ("method", "checkpoints", "success_rate", "distance", "reward", "falls", "commands")


def write_markdown(summaries: list[dict], path: str | Path, preamble: str | Path | None = None) -> Path:
    """One Markdown file of several suites' sections, their plots copied to ``img/results`` beside it."""
    path = Path(path)
    images = path.parent / "img" / "results"
    images.mkdir(parents=True, exist_ok=True)
    parts = [Path(preamble).read_text().rstrip() + "\n"] if preamble else []
    for summary in summaries:
        section = Path(summary["out"], "results.md").read_text()
        for image in map(Path, summary["images"] + summary.get("videos", [])):
            (images / image.name).write_bytes(image.read_bytes())
            section = section.replace(f"]({image.relative_to(summary['out']).as_posix()})", f"](img/results/{image.name})")
        parts.append(section)
    path.write_text("\n".join(parts))
    return path


def _cell(result: dict, paper: float | None) -> str:
    """``mean [low, high]``, the paper's figure in parentheses where the suite gives it."""
    i = result["interval"]
    text = f"{result['success_rate']:.2f} [{i['low']:.2f}, {i['high']:.2f}]"
    return text + (f" ({paper:.1f})" if paper is not None else "")


def _method_label(method: Method) -> str:
    return method.name + (" †" if method.seeds == "first" else "")


def markdown(suite: Suite, behaviours: list[Target], table: dict, neurons: int, images: list[Path], out: Path,
             diffs: list[dict] | None = None) -> str:  # fmt: skip
    """The suite's tables as Markdown: means with 95% bootstrap intervals; the paper's figures, where the suite
    gives them, in parentheses."""
    names = [b.name for b in behaviours]
    r, e = suite.rollout, suite.edit
    seeds = r.all_seeds
    lines = [
        f"## {suite.name}: locating success (Table II) and fine-tuning cost (Fig. 6)",
        "",
        f"`{suite.policy}` on `{suite.env}` ({neurons} neurons). Rollouts: {r.episodes} episodes x {r.steps} steps for each "
        f"of the rollout seeds {', '.join(map(str, seeds))} (one run store each); {suite.repeats} intervention moments per "
        f"episode. Each method's top {suite.top} candidates per behaviour are fine-tuned alone by the bounded search "
        f"(the edit's rule: |e| within its bound, on the located sign; at most {e.max_iterations} rounds, tolerance "
        f"{e.tolerance}) on {e.episodes} recorded episodes, edited from step {e.start} for {e.duration} steps, then judged "
        f"by the behaviour's success criteria on {e.heldout} **held-out** episodes that did not tune them (fresh seeds, the "
        "same for every method of a rollout seed). Success rate: the share of candidates that evoke the behaviour, the "
        "mean over seeds and candidates, with a 95% two-level bootstrap interval (seeds, then candidates within a seed). "
        "A K-neuron row has one candidate per seed (the set locate fits); the random row draws its candidates uniformly "
        "from the Eq. 5 pool, with random signs, several draws per seed; the secant row is the unbounded, sign-flipping "
        "search of earlier versions. † : on the first rollout seed only."
        + (" The paper's figure in parentheses." if suite.paper else ""),
        "",
        "| method | " + " | ".join(names) + " | mean iterations | successes with a flipped sign |",
        "| --- | " + " | ".join("---:" for _ in names) + " | ---: | ---: |",
    ]
    for method in suite.methods:
        row, paper = table[method.name], (suite.paper or {}).get(method.name, {})
        iterations = np.mean([row[b]["mean_iterations"] for b in names])
        flipped = _flipped(row, names)
        lines.append(f"| {_method_label(method)} | " + " | ".join(_cell(row[b], paper.get(b)) for b in names) + f" | {iterations:.2f} | {flipped} |")
    if diffs:
        lines += [
            "",
            "Differences of success rate, the first X-neuron row minus each control (paired by rollout seed; mean and 95% "
            "bootstrap interval; an interval above 0 means the X-neuron row is better):",
            "",
            "| difference | " + " | ".join(names) + " |",
            "| --- | " + " | ".join("---:" for _ in names) + " |",
        ]
        for pair in dict.fromkeys((d["minuend"], d["subtrahend"]) for d in diffs):
            cells = {d["behaviour"]: d for d in diffs if (d["minuend"], d["subtrahend"]) == pair}
            lines.append(f"| {pair[0]} − {pair[1]} | " + " | ".join(
                f"{cells[b]['mean']:+.2f} [{cells[b]['low']:+.2f}, {cells[b]['high']:+.2f}]" for b in names) + " |")  # fmt: skip
    lines += [
        "",
        "Per method, over the behaviours: the mean success rate judged on held-out episodes and, for comparison, on the "
        "tuning episodes themselves (in-sample, as earlier versions judged); the share of rollout seeds whose top-1 "
        "candidate evokes the behaviour, averaged over behaviours; the mean search rounds; the mean side effect of the "
        "first seed's top-1 candidates (mean |change| of the attributes the target does not name, in rollout standard "
        "deviations):",
        "",
        "| method | held-out success | in-sample success | top-1 evokes | mean iterations | top-1 side effect |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for method in suite.methods:
        cells = [table[method.name][b] for b in names]
        lines.append(
            f"| {_method_label(method)} | {np.mean([c['success_rate'] for c in cells]):.2f} | "
            f"{np.mean([c['success_rate_tuning'] for c in cells]):.2f} | {np.mean([c['top1_evoked'] for c in cells]):.2f} | "
            f"{np.mean([c['mean_iterations'] for c in cells]):.2f} | {np.mean([c['candidates'][0]['side_effect'] for c in cells]):.2f} |"
        )
    lines += ["", f"Top-1 candidate of each method on rollout seed {seeds[0]} (share: of the target on the tuning episodes; "
              "held-out share: on the held-out ones; side effect in rollout std units):", ""]  # fmt: skip
    lines += ["| method | behaviour | neurons | edit | bound | search | share | held-out share | side effect | held-out episodes passed |",
              "| --- | --- | --- | ---: | ---: | --- | ---: | ---: | ---: | ---: |"]  # fmt: skip
    for method in suite.methods:
        for b in names:
            cell = table[method.name][b]
            c = cell["candidates"][0]
            held = "—" if c["heldout_share"] is None else f"{c['heldout_share']:.2f}"
            lines.append(
                f"| {_method_label(method)} | {b} | {', '.join(c['neurons'])} | {_edit_text(c)} | {c['bound']:.3g} | {c['status']}, "
                f"{c['iterations']} rounds | {c['share']:.2f} | {held} | {c['side_effect']:.3f} | {c['episodes_passed']}/{cell['heldout_episodes']} |"
            )
    lines += [""] + [f"![{p.stem}]({p.relative_to(out).as_posix()})" for p in images] + [""]
    return "\n".join(lines)


def _flipped(row: dict, names: list[str]) -> str:
    """The share of a row's successes (over behaviours) whose edit has the sign opposite to the located one."""
    shares = [(row[b]["flipped_share"], sum(sum(g) for g in row[b]["groups"])) for b in names]
    total = sum(n for _, n in shares)
    return "—" if not total else f"{sum(f * n for f, n in shares) / total:.2f}"


def _edit_text(candidate: dict) -> str:
    """``= v`` for an overwrite, ``+= e`` for one neuron, ``x s`` (s times each neuron's ê_n) for a set."""
    if candidate["mode"] == "set":
        return f"= {candidate['value'] + candidate['base']:.3g}"
    if len(candidate["neurons"]) > 1:
        return f"x {candidate['value']:.3g} of ê"
    return f"+= {candidate['value']:.3g}"


def plot_results(suite: Suite, behaviours: list[Target], table: dict, out_dir: Path, shared: list[dict] | None = None,
                 course_rows: list[dict] | None = None, course_paths: list[np.ndarray] | None = None) -> list[Path]:  # fmt: skip
    from xneuron_cli.plots import cost_plot, course_plot, locating_plot, shared_control_plot

    names = [b.name for b in behaviours]
    paths = [locating_plot([m.name for m in suite.methods], names, table, out_dir / f"{suite.name}-locating.png")]
    windows = [m for m in suite.methods if m.kind == "xneuron" and m.neurons == 1 and not m.signed and m.normalize == "none"
               and m.search == "bounded"]  # fmt: skip
    if len({m.window for m in windows}) > 1:
        paths.append(cost_plot([(m.window, m.name) for m in windows], names, table, out_dir / f"{suite.name}-cost.png"))
    if shared:
        paths.append(shared_control_plot(shared, out_dir / f"{suite.name}-shared-control.png"))
    if course_rows and course_paths:
        from xneuron_cli.shared_control import DEFAULT_CHECKPOINTS, DEFAULT_RADIUS

        block = suite.course or {}
        checkpoints, radius = block.get("checkpoints", DEFAULT_CHECKPOINTS), block.get("radius", DEFAULT_RADIUS)
        paths.append(course_plot(course_rows, course_paths, checkpoints, radius, out_dir / f"{suite.name}-course.png"))
    return paths


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


def _num(value: float | None, digits: int = 2) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def control_markdown(suite: Suite, control: dict) -> str:
    """The shared-control (Fig. 3) and checkpoint-course (Table I) tables, where the suite has them."""
    lines: list[str] = []
    if control.get("shared_control"):
        block = suite.shared_control
        lines += [
            f"## {suite.name}: shared control across traffic densities (Fig. 3)",
            "",
            f"A scripted commander (xneuron_cli/shared_control.py) stands in for the human driver and issues "
            f"{', '.join(block['commands'])}; each method turns them into its own neuron edits (its chosen candidate per "
            f"behaviour above: the best-ranked one that evoked it). The original policy gets no commands. "
            f"{block.get('obstacles', 3)} obstacles per episode; "
            f"{_count(control['shared_control'][0]['episodes'], 'episode')} per density, the same seeds for every method. Time to "
            "destination is over the successful episodes only; commands issued counts command onsets per episode.",
            "",
            "| density | method | success rate | total cost | time to destination (s) | episode reward | commands issued |",
            "| ---: | --- | ---: | ---: | ---: | ---: | ---: |",
        ]
        for r in control["shared_control"]:
            lines.append(
                f"| {r['density']} | {r['method']} | {r['success_rate']:.2f} | {r['total_cost']:.2f} | {_num(r['time_s'], 1)} | "
                f"{r['reward']:.1f} | {r['commands']:.1f} |"
            )
        lines.append("")
    if control.get("course"):
        rows = control["course"]
        block = suite.course or {}
        held = "held while the bearing error asks for them (sustained edits re-tuned on steps "
        held += f"{block['tune']['start']}+ of the rollout)" if block.get("tune") else ""
        lines += [
            f"## {suite.name}: checkpoint course (Table I)",
            "",
            f"A scripted commander steers toward the next of {rows[0]['checkpoints_total']} checkpoints by the bearing error "
            "to it (xneuron_cli/shared_control.py): with graded turns "
            + (held if held else "pulsed for their hold")
            + "; a PID row overwrites the method's turning neuron with a heading-error PID every step, as Policy "
            "Dissection's tracking experiment does; the original policy gets no commands. Means over "
            f"{_count(rows[0]['episodes'], 'episode')} (the same seeds for every method); distance is the torso's path length.",
            "",
            "| method | checkpoints passed | success rate | falls | distance (m) | episode reward | commands issued |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for r in rows:
            lines.append(
                f"| {r['method']} | {r['checkpoints']:.1f} / {r['checkpoints_total']} | {r['success_rate']:.2f} | {r['falls']}/{r['episodes']} | "
                f"{r['distance']:.2f} | {r['reward']:.1f} | {r['commands']:.1f} |"
            )
        lines.append("")
    return "\n".join(lines)


# -- shared control (Fig. 3) and the checkpoint course (Table I) ---------------------------------------


def chosen(cell: dict) -> dict:
    """The candidate a method uses for a command: its best-ranked one that evoked the behaviour, else its top one."""
    return next((c for c in cell["candidates"] if c["evoked"]), cell["candidates"][0])


def method_commands(suite: Suite, method: Method, store: Store, table: dict, names: dict[str, str]) -> CommandsFile:
    """A commands file of ``method``'s edits: command name -> the behaviour whose chosen candidate it applies."""
    roll = store.group("rollout")
    keys = assign_keys(list(names), {})
    commands = {}
    for command, behaviour in names.items():
        if behaviour not in table[method.name]:
            raise XNeuronError(f"suite {suite.name}: command {command} names behaviour {behaviour!r}, which the suite does not evaluate")
        c = chosen(table[method.name][behaviour])
        commands[command] = {
            "key": keys[command],
            "hold": suite.edit.duration,
            "edits": _edits(store, method, behaviour, c),
            "description": f"{method.name}: {behaviour} ({', '.join(c['neurons'])}, {_edit_text(c)})",
        }
    config = roll.attrs["config"]
    return CommandsFile(env=config["env"], policy_fingerprint=config["policy_fingerprint"], commands=commands)


def _edits(store: Store, method: Method, behaviour: str, c: dict) -> list[dict]:
    if c["mode"] == "set":
        return [{"neuron": c["neurons"][0], "value": c["value"] + c["base"], "mode": "set"}]
    if len(c["neurons"]) == 1:
        return [{"neuron": c["neurons"][0], "value": c["value"]}]
    located = store.group(f"locate/{behaviour}{'.signed' if method.signed else ''}.k{method.neurons}").attrs["set"]
    magnitude = store.group("intervene").attrs["magnitude"]
    names = store.group("rollout").attrs["neuron_names"]
    return [{"neuron": names[j], "value": c["value"] * magnitude * k} for j, k in zip(located["index"], located["coefficient"])]


def _control_methods(suite: Suite, block: dict, stores: dict[str, Store], table: dict, results: Store | None = None,
                     force: bool = False) -> tuple[dict, dict]:  # fmt: skip
    """``(methods for shared_control or the course, the rest of the block as kwargs)``: the original policy first.

    A course block may ask for ``tune: {start, duration}``: each method's commands are then re-tuned on that
    window as sustained edits (X-neuron: the pipeline's ``edit`` of the located neuron into its store; Policy
    Dissection: the same bounded search of its chosen neuron's overwrite), held while the commander wants
    them. ``pid: {method, kp, ki, kd}`` adds that method's heading-PID row (Policy Dissection's tracking mode).
    """
    kwargs = dict(block)
    wanted, names = kwargs.pop("methods", None), kwargs.pop("commands", None)
    tune, pid = kwargs.pop("tune", None), kwargs.pop("pid", None)
    if not wanted or not names:
        raise XNeuronError(f"suite {suite.name}: shared_control and course need methods: [...] and commands: {{command: behaviour}}")
    by_name = {m.name: m for m in suite.methods}
    methods: dict[str, Any] = {"original": None}
    for name in [*wanted, *([pid["method"]] if pid else [])]:
        if name not in by_name:
            raise XNeuronError(f"suite {suite.name}: shared control names method {name!r}, which is not among the suite's methods")
    for name in wanted:
        method, store = by_name[name], stores[_variant(by_name[name])]
        if tune:
            methods[name] = sustained_commands(suite, method, store, table, names, tune, results, force)
        else:
            methods[name] = method_commands(suite, method, store, table, names)
    if tune:  # a held turn stays on at most the window it was tuned for
        steps = suite.rollout.steps
        kwargs.setdefault("max_hold", steps - int(tune["start"]) if tune.get("duration", "end") == "end" else int(tune["duration"]))
    if pid:
        method = by_name[pid["method"]]
        methods[f"{pid['method']} (PID)"] = heading_pid(suite, method, stores[_variant(method)], table, names, pid)
    return methods, kwargs


def heading_pid(suite: Suite, method: Method, store: Store, table: dict, names: dict[str, str], options: dict):
    """Policy Dissection's tracking mode on the course: a PID on the heading error overwrites its turn-left neuron
    (its chosen candidate for the turn_left command's behaviour), around the neuron's rollout mean."""
    from xneuron_cli.neurons import flat_index
    from xneuron_cli.shared_control import HeadingPID

    role = next((r for r in ("turn_left", "turn_left_sharp") if r in names), None)
    if role is None:
        raise XNeuronError(f"suite {suite.name}: the pid row needs a turn_left command to take its neuron from")
    c = chosen(table[method.name][names[role]])
    gains = {k: float(options[k]) for k in ("kp", "ki", "kd") if k in options}
    index = flat_index(c["neurons"][0], store.group("rollout").attrs["layer_sizes"])
    base = c["base"] if c["base"] is not None else 0.0
    return HeadingPID(c["neurons"][0], index, base, int(c["sign"]), float(c["bound"]), **gains)


def sustained_commands(suite: Suite, method: Method, store: Store, table: dict, names: dict[str, str], tune: dict,
                       results: Store | None, force: bool) -> CommandsFile:  # fmt: skip
    """``method``'s course commands re-tuned as sustained edits on the window ``tune`` (see :func:`_control_methods`)."""
    roll = store.group("rollout")
    keys = assign_keys(list(names), {})
    commands, reached = {}, {}
    for command, behaviour in names.items():
        if behaviour not in table[method.name]:
            raise XNeuronError(f"suite {suite.name}: command {command} names behaviour {behaviour!r}, which the suite does not evaluate")
        target = next(b for b in load_suite_behaviours(suite) if b.name == behaviour)
        c = chosen(table[method.name][behaviour])
        if method.kind == "xneuron" and method.neurons == 1:
            located = target.model_copy(update={"name": f"{_located_name(target, method)}.course"})
            locate(store, located, top=3, signed=method.signed)
            result, _ = edit_step(store, located, start=int(tune["start"]), duration=tune.get("duration", "end"))
            edits = [{"neuron": n, "value": v} for n, v in result["edits"].items()]
            status = result["status"]
            text = ", ".join(f"{n} += {v:.3g}" for n, v in result["edits"].items()) + f" ({status})"
        else:
            value, status = _tuned_value(suite, method, store, target, c, tune, results, force)
            c = c | {"value": value}
            edits, text = _edits(store, method, behaviour, c), f"{', '.join(c['neurons'])}, {_edit_text(c)} ({status})"
        commands[command] = {"key": keys[command], "sustained": True, "edits": edits, "description": f"{method.name}: {behaviour}, {text}"}
        reached[command] = status == "reached"
    # a command whose tuning did not reach its target is left out (a human would not use a turn that does not
    # turn), unless none reached: then all are kept, so the row still runs
    usable = {k: v for k, v in commands.items() if reached[k]}
    config = roll.attrs["config"]
    return CommandsFile(env=config["env"], policy_fingerprint=config["policy_fingerprint"], commands=usable or commands)


def load_suite_behaviours(suite: Suite) -> list[Target]:
    return SUITE_BEHAVIOURS[suite.name]


#: The behaviours of each loaded suite (by name), for the control experiments that re-tune them.
SUITE_BEHAVIOURS: dict[str, list[Target]] = {}


def _tuned_value(suite: Suite, method: Method, store: Store, target: Target, c: dict, tune: dict, results: Store | None,
                 force: bool) -> tuple[float, str]:  # fmt: skip
    """The bounded search of one chosen candidate (Policy Dissection's overwrite, or a set's scale) on the
    sustained window ``tune``, cached in ``results``."""
    roll = store.group("rollout")
    steps = roll.attrs["config"]["steps"]
    start = int(tune["start"])
    duration = steps - start if tune.get("duration", "end") == "end" else int(tune["duration"])
    step = f"course-tuning/{method.name}/{target.name}"
    config = {"candidate": c, "tune": {"start": start, "duration": duration}, "rollout": roll.attrs["config"]}
    if results is not None:
        with results.writing(step):
            _, status = results.begin(step, to_jsonable(config), force)
            if status == "cached":
                got = results.group(step).attrs["result"]
                return got["value"], got["status"]
    value, status = _search_one(suite, method, store, target, c, start, duration)
    if results is not None:
        with results.writing(step):
            results.complete(step, result={"value": value, "status": status})
    return value, status


def _search_one(suite: Suite, method: Method, store: Store, target: Target, c: dict, start: int, duration: int) -> tuple[float, str]:
    roll = store.group("rollout")
    names = roll.attrs["attribute_names"]
    vector = target_vector(target, names, roll.attrs["config"]["env"])
    lengths = roll["length"][:]
    usable = [s for s in range(len(lengths)) if lengths[s] >= start + duration][: suite.edit.episodes]
    if not usable:
        raise XNeuronError(f"no recorded episode lasts {start + duration} steps; use an earlier course tune start")
    neuron_names = roll.attrs["neuron_names"]
    env, policy = open_from_store(store)
    try:
        direction = np.zeros(policy.n_neurons)
        if len(c["neurons"]) == 1:
            direction[neuron_names.index(c["neurons"][0])] = 1.0
        else:
            for n, v in zip(c["neurons"], c.get("unit", [])):
                direction[neuron_names.index(n)] = v
        base = None
        if method.kind == "dissect":
            base = np.nanmean(roll["activations"][:].reshape(-1, policy.n_neurons), axis=0).astype(np.float64)
        runner = EditRunner.from_rollout(env, policy, roll, usable, start, duration, direction, base=base)
        steps = searcher(vector, (int(c["sign"]),), float(c["bound"]), suite.edit.tolerance, suite.edit.max_iterations, [c["value"]],
                         not target.success.no_failure if target.success else False)  # fmt: skip
        outcome = drive_many([steps], lambda rows: runner.evaluate([v for _, v in rows]))[0]
    finally:
        env.close()
    return outcome.best.value, outcome.status


def evaluate_control(
    suite: Suite, kind: str, stores: dict[str, Store], table: dict, results: Store, force: bool = False,
    video: Path | None = None,
) -> list[dict] | None:  # fmt: skip
    """Rows of ``shared_control.drive`` (kind ``shared_control``) or ``course`` (kind ``course``), cached in ``results``;
    the course's paths are kept as arrays ``course/paths/<k>`` (one per row), and ``video`` films one episode."""
    from xneuron_cli import shared_control

    block = getattr(suite, kind)
    if block is None:
        return None
    methods, kwargs = _control_methods(suite, block, stores, table, results, force)
    run = shared_control.drive if kind == "shared_control" else shared_control.course
    if kind == "course":
        kwargs = {"env": suite.env, "env_kwargs": suite.env_kwargs} | kwargs
        filmed = kwargs.pop("video", None)
        if filmed and video is not None:
            kwargs["video"] = (filmed, video)
    described = {k: v.model_dump() if hasattr(v, "model_dump") else (vars(v) if v is not None else None) for k, v in methods.items()}
    config = {"block": block, "commands": described, "policy": suite.policy}
    with results.writing(kind):
        group, status = results.begin(kind, to_jsonable(config), force)
        if status != "cached":
            try:
                rows = run(suite.policy, methods, **kwargs)
            except TypeError as exc:
                raise XNeuronError(f"suite {suite.name}: bad {kind} option: {exc}") from None
            for k, row in enumerate(rows):
                paths = row.pop("paths", None)
                if paths:
                    longest = max(len(p) for p in paths)
                    padded = np.full((len(paths), longest, 2), np.nan)
                    for e, p in enumerate(paths):
                        padded[e, : len(p)] = p
                    results.array(group, f"paths_{k}", padded.shape, padded.shape, "float64", np.nan)[...] = padded
            results.complete(kind, rows=to_jsonable(rows))
    return results.group(kind).attrs["rows"]


def course_paths(results: Store, rows: list[dict]) -> list[np.ndarray]:
    """Each course row's paths (E, T, 2), NaN after an episode's end, as :func:`evaluate_control` kept them."""
    group = results.group("course")
    return [group[f"paths_{k}"][:] for k in range(len(rows))]
