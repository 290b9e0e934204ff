"""The locating comparison (the paper's Table II and Fig. 6): each method's top candidates per behaviour, tuned alone by
the same bounded search on recorded episodes and judged by the behaviour's criteria on fresh held-out ones.

A method is Policy Dissection (spectral matching; its edit overwrites the activation), X-neuron with a window
and matching options (its edit adds to it), or random neurons from the Eq. 5 pool (the control); each runs on
its own variant store (:func:`variant`) of every rollout seed it uses.
"""

from __future__ import annotations

import numpy as np

from xneuron_cli.baselines.dissect import nearest
from xneuron_cli.config import LocateConfig, Method, Suite, Target
from xneuron_cli.errors import XNeuronError
from xneuron_cli.experiments.judging import check_criteria, passes
from xneuron_cli.experiments.stats import bootstrap_difference, bootstrap_mean
from xneuron_cli.method.edit import Candidate, neuron_candidate, set_candidate
from xneuron_cli.method.directions import unit_lengths, unit_names
from xneuron_cli.method.effects import attribute_scale, distances, eq5_alpha, eq5_pool, target_vector
from xneuron_cli.method.interpret import scale_of
from xneuron_cli.method.intervene import default_magnitude
from xneuron_cli.method.locate import locate
from xneuron_cli.method.runner import EditRunner, heldout_seeds
from xneuron_cli.method.search import SearchResult, bound_of, drive_many, searcher, secant_search, share
from xneuron_cli.sim.pair import open_from_store
from xneuron_cli.sim.units import Progress
from xneuron_cli.store import Store, to_jsonable
from xneuron_cli.store.records import DISSECT, INTERPRET, ROLLOUT, LocatedSet, RolloutInfo
from xneuron_cli.store.steps import Step, run_step


def variant(method: Method) -> str:
    """The run store a method is computed on (random neurons are drawn from the w = 1 store's Eq. 5 pool)."""
    if method.kind == "dissect":
        return "dissect-faithful" if method.faithful else "dissect"
    window = 1 if method.kind == "random" else method.window
    units = "" if method.units == "neurons" else f"-{method.units}"
    return f"w{window}" + ("-std" if method.normalize == "std" else "") + (f"-screen{method.screen}" if method.screen else "") + units


def located_name(behaviour: str, method: Method) -> str:
    """The name a behaviour is located under for a method (its matching options in the name: each is its own ranking)."""
    suffix = (".signed" if method.signed else "") + (f".k{method.neurons}" if method.neurons > 1 else "")
    return behaviour + suffix + (".twins" if method.twins else "")


def method_seeds(suite: Suite, method: Method) -> list[int]:
    """The rollout seeds a method's row runs on: all of the suite's, or its first (``seeds: first``)."""
    seeds = suite.rollout.all_seeds
    return seeds[:1] if method.seeds == "first" else seeds


def locating_step(method: Method, behaviour: Target, seed: int) -> str:
    """The results store's group of one (method, behaviour, rollout seed) cell."""
    return f"locating/{method.name}/{behaviour.name}/s{seed}"


def candidates(store: Store, method: Method, behaviour: Target, top: int, seed: int = 0, bound: float | None = None) -> list[Candidate]:
    """The method's top candidates for the behaviour, as ``edit`` makes them (random: every draw's, in order);
    ``bound``: the suite's edit bound, else each neuron's own."""
    info = RolloutInfo.read(store)
    vector = target_vector(behaviour, info.attribute_names, info.env)
    if method.kind == "dissect":
        return dissect_candidates(store, vector, top, bound)
    if method.kind == "random":
        draws = [pick for draw in random_draws(store, method, top, seed) for pick in draw]
        return [neuron_candidate(store, j, vector, s, rank, bound=bound) for rank, (j, s) in enumerate(draws, start=1)]
    if method.units == "steering":  # the behaviour's own steering vector in each layer, nearest in preference first
        own = [j for j, n in enumerate(unit_names(store)) if n.split(":", 1)[1] == behaviour.name]
        dist = distances(store.read(INTERPRET, "preference")[own], vector / scale_of(store))
        order = [own[k] for k in np.argsort(dist, kind="stable")]
        return [neuron_candidate(store, j, vector, None, rank, bound=bound) for rank, j in enumerate(order, start=1)]
    named = behaviour.model_copy(update={"name": located_name(behaviour.name, method)})
    ranked = locate(store, named, LocateConfig(top=top, signed=method.signed, neurons=method.neurons, twins=method.twins))
    if method.neurons > 1:
        members = ranked["set"]["neurons"]
        located = LocatedSet([m["index"] for m in members], [m["coefficient"] for m in members], 0.0)
        return [set_candidate(store, located, bound)]
    return [neuron_candidate(store, c["index"], vector, c.get("sign", 1), rank, bound=bound)
            for rank, c in enumerate(ranked["candidates"], start=1)]  # fmt: skip


def dissect_candidates(store: Store, vector: np.ndarray, top: int, bound: float | None = None) -> list[Candidate]:
    """Policy Dissection's candidates: the neurons nearest in spectrum to the one attribute the target asks most of
    (in rollout std units), each searched from the intervention magnitude with the sign of the match."""
    rollout = store.group(ROLLOUT)
    info = RolloutInfo.of(rollout)
    scaled = np.abs(vector) / attribute_scale(rollout["attributes"][:], "std")
    m = int(np.argmax(scaled))
    order, signs = nearest(store, m, top)
    signs = signs * int(np.sign(vector[m]))
    magnitude, out = default_magnitude(info), []
    for rank, (j, s) in enumerate(zip(order, signs), start=1):
        direction = np.zeros(len(info.neuron_names))
        direction[int(j)] = 1.0
        limit = bound or bound_of(magnitude, store.read(ROLLOUT, "activations")[:, :, int(j)])
        out.append(Candidate(info.neuron_names[int(j)], int(j), direction, int(s), limit, {"dissect": int(s) * magnitude}, rank, "dissect"))
    return out


def random_pool(store: Store) -> np.ndarray:
    """Every neuron of the store that passes Eq. 5 with locate's defaults: the pool random draws come from."""
    interp, defaults = store.group(INTERPRET), LocateConfig()
    impact = interp["impact"][:]
    return eq5_pool(impact, interp["preference_factor"][:], eq5_alpha(impact, defaults.alpha), defaults.beta)


def random_draws(store: Store, method: Method, top: int, seed: int) -> list[list[tuple[int, int]]]:
    """``method.draws`` draws of ``top`` distinct neurons, uniform over the Eq. 5 pool, each with a sign drawn
    uniformly too (a random neuron carries no sign): the same draws for every behaviour of a rollout seed."""
    pool = random_pool(store)
    rng = np.random.default_rng([method.random_seed, seed])
    draws = []
    for _ in range(method.draws):
        picked = rng.choice(pool, size=min(top, len(pool)), replace=False)
        signs = rng.choice([-1, 1], size=len(picked))
        draws.append([(int(j), int(s)) for j, s in zip(picked, signs)])
    return draws


def _searches(method: Method, cands: list[Candidate], vector: np.ndarray, suite: Suite, failure_ok: bool) -> list:
    """Each candidate's search from its estimate within its bound (a :func:`searcher` generator, or
    :func:`secant_search` for the secant variant)."""
    e = suite.edit
    if method.search == "secant":
        return [secant_search(vector, c.estimate, e.max_iterations, e.tolerance) for c in cands]
    return [searcher(vector, (c.sign,), c.bound, e.tolerance, e.max_iterations, [c.estimate], failure_ok) for c in cands]


def _tune(runner: EditRunner, cands: list[Candidate], searches: list) -> list[SearchResult]:
    """Every candidate's search on the tuning episodes, in lockstep: each round, every unfinished search's values
    (the bounded search's grid or bracket, the secant variant's one value) in one batch."""
    directions = np.stack([c.direction for c in cands])
    rows = lambda batch: runner.evaluate([v for _, v in batch], directions[[k for k, _ in batch]])  # noqa: E731
    return drive_many(searches, rows)


def _judge(runner: EditRunner, cands: list[Candidate], values: list[float], behaviour: Target, steps: int, names: list[str]) -> list[list[bool]]:
    """Whether each candidate's edit passes the behaviour's criteria on each of the runner's episodes (one batch)."""
    if not runner.snapshots:
        return [[] for _ in cands]
    traces, failed, _ = runner.run_many(values, np.stack([c.direction for c in cands]), steps)
    base = runner.baselines[:, :steps]
    return [[passes(traces[k, e], base[e], failed[k, e], behaviour.success, names) for e in range(len(runner.snapshots))]
            for k in range(len(cands))]  # fmt: skip


def _heldout(store: Store, env, policy, seed: int, suite: Suite, judged: int, base: np.ndarray | None,
             cache: dict, memo: dict | None = None) -> tuple[EditRunner, list[int]]:  # fmt: skip
    """The held-out runner of a cell and its episode seeds. Its episodes (run unedited to the edit's start, kept if
    they last ``judged`` steps) depend on the rollout and the edit's timing only, so ``cache`` keeps them for every
    method and behaviour of the rollout seed: each cell's runner is made from them with its own edit mode."""
    e, made = suite.edit, RolloutInfo.read(store)
    zeros = np.zeros(len(made.neuron_names))
    key = (repr(to_jsonable(made.config)), seed, e.start, e.duration, e.heldout, judged)
    if key not in cache:
        exclude = [int(x) for x in store.read(ROLLOUT, "episode_seeds")]
        held, used = EditRunner.fresh(env, policy, heldout_seeds(seed, 4 * e.heldout, exclude), e.start, e.duration, zeros,
                                      e.heldout, horizon=judged)  # fmt: skip
        cache[key] = (held.snapshots, held.baselines, used)
    snapshots, baselines, used = cache[key]
    return EditRunner(env, policy, list(snapshots), baselines, e.start, e.duration, zeros, base=base, memo=memo), list(used)


def _locate_and_try(store: Store, method: Method, behaviour: Target, suite: Suite, seed: int, heldout: dict | None = None,
                    memo: dict | None = None) -> dict:  # fmt: skip
    """One (method, behaviour, rollout seed) cell: every candidate searched on the tuning episodes and judged on
    held-out episodes (fresh, never used to tune; the same for every method of this seed; ``heldout``: a cache of
    them for the cells of one run, :func:`_heldout`). ``memo``: the branches already run for this behaviour and
    seed (another method's candidate is often the same neuron, searched to the same values)."""
    heldout = {} if heldout is None else heldout
    roll = store.group(ROLLOUT)
    info = RolloutInfo.of(roll)
    names, steps, lengths = info.attribute_names, info.steps, store.read(ROLLOUT, "length")
    e = suite.edit
    judged = max(e.duration, behaviour.success.steps or e.duration)
    if e.start + judged > steps:
        raise XNeuronError(f"suite edit start {e.start} + {judged} judged steps runs past the {steps}-step episodes; shorten them")
    usable = [s for s in range(len(lengths)) if lengths[s] >= e.start + judged][: e.episodes]
    if not usable:
        raise XNeuronError(f"no recorded episode lasts {e.start + judged} steps; use an earlier edit start in the suite")
    vector = target_vector(behaviour, names, info.env)
    env, policy = open_from_store(store)
    try:
        zeros = np.zeros(policy.n_neurons)
        base = np.nanmean(store.read(ROLLOUT, "activations")[:].reshape(-1, policy.n_neurons), axis=0).astype(np.float64) if method.kind == "dissect" else None
        tuning = EditRunner.from_rollout(env, policy, roll, usable, e.start, e.duration, zeros, horizon=judged, base=base, memo=memo)
        held, held_seeds = _heldout(store, env, policy, seed, suite, judged, base, heldout, memo)
        cands = candidates(store, method, behaviour, suite.top, seed, e.bound)
        outcomes = _tune(tuning, cands, _searches(method, cands, vector, suite, not behaviour.success.no_failure))
        values = [o.best.value for o in outcomes]
        in_sample = _judge(tuning, cands, values, behaviour, judged, names)
        held_out = _judge(held, cands, values, behaviour, judged, names)
        held_changes = held.evaluate(values, np.stack([c.direction for c in cands])) if held.snapshots else [None] * len(cands)
        std = attribute_scale(store.read(ROLLOUT, "attributes")[:], "std")  # once: every candidate's side effect is in these units
    finally:
        env.close()
    unnamed = [m for m, a in enumerate(names) if a not in behaviour.delta]
    share_of = behaviour.success.episodes_share
    tried = []
    for k, (cand, outcome) in enumerate(zip(cands, outcomes)):
        best = outcome.best
        tried.append({
            "neurons": cand.neurons,
            "sign": cand.sign,
            "value": best.value,
            "mode": "set" if method.kind == "dissect" else "add",
            "base": float(base[cand.index]) if base is not None else None,
            "bound": cand.bound,
            "status": outcome.status,
            "iterations": outcome.rounds,
            "evaluations": len(outcome.history),
            "share": share(best.change, vector),
            "heldout_share": share(held_changes[k].change, vector) if held_changes[k] is not None else None,
            "flipped": bool(np.sign(best.value) not in (0, cand.sign)),
            "side_effect": float(np.mean(np.abs(best.change[unnamed]) / std[unnamed])) if unnamed else 0.0,
            "episodes_passed": int(sum(held_out[k])),
            "heldout_passes": [int(v) for v in held_out[k]],  # per held-out episode, for the intervals' third level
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
    cell pools its seeds (:func:`pool_cell`). Run behaviour by behaviour and seed by seed, so that the methods
    of one share the branches they have in common (``memo``) and the memo is dropped after them."""
    cells: dict[tuple[str, str, int], dict] = {}
    heldout: dict = {}  # every cell's held-out episodes, run once per rollout seed (:func:`_heldout`)
    for behaviour in behaviours:
        for seed in suite.rollout.all_seeds:
            memo: dict = {}  # the branches of this behaviour and seed, for all its methods (:class:`EditRunner`)
            for method in [m for m in suite.methods if seed in method_seeds(suite, m)]:
                store = stores[(seed, variant(method))]
                made = RolloutInfo.read(store)
                upstream = store.group(DISSECT if method.kind == "dissect" else INTERPRET).attrs["config"]
                check_criteria(behaviour.success, made.attribute_names, behaviour.name)
                step = locating_step(method, behaviour, seed)
                config = {
                    "method": method.model_dump(), "behaviour": behaviour.model_dump(), "edit": suite.edit.model_dump(),
                    "top": suite.top, "rollout": made.config, "upstream": upstream,
                }  # fmt: skip
                run_step(results, _cell_step(step, config, store, method, behaviour, suite, seed, heldout, memo), force)
                cells[(method.name, behaviour.name, seed)] = results.group(step).attrs["result"]
                if progress:
                    progress(1)
    return {m.name: {b.name: pool_cell([cells[(m.name, b.name, s)] for s in method_seeds(suite, m)], b.success.episodes_share)
                     for b in behaviours} for m in suite.methods}  # fmt: skip


def _cell_step(step: str, config: dict, *cell: object) -> Step:
    """One (method, behaviour, rollout seed) cell as a step of the results store: :func:`_locate_and_try` of ``cell``."""
    return Step(step, to_jsonable(config), lambda group, status: {"result": to_jsonable(_locate_and_try(*cell))})


def episode_passes(per_seed: list[dict], share: float) -> tuple[list[list[list[int]]], float] | None:
    """Per seed, every candidate's verdict on each held-out episode, and the share it must pass (the intervals' third
    level, stats.py); None for results recorded before the verdicts were kept."""
    if not all("heldout_passes" in c for r in per_seed for c in r["candidates"]):
        return None
    return [[c["heldout_passes"] for c in r["candidates"]] for r in per_seed], share


def pool_cell(per_seed: list[dict], share: float | None = None) -> dict:
    """A table cell from its seeds: the mean success rate over seeds and candidates with its bootstrap interval
    (seeds, candidates and, with the behaviour's ``share``, held-out episodes resampled), the seeds' own rates, and
    the first seed's candidates (the ones commands are made from)."""
    groups = [[float(c["evoked"]) for c in r["candidates"]] for r in per_seed]
    successes = [c for r in per_seed for c in r["candidates"] if c["evoked"]]
    passes = episode_passes(per_seed, share) if share is not None else None
    interval = bootstrap_mean(groups, episodes=passes)
    return {
        "success_rate": interval["mean"],
        "interval": interval,
        "success_rate_tuning": float(np.mean([r["success_rate_tuning"] for r in per_seed])),
        "seed_rates": [r["success_rate"] for r in per_seed],
        "seeds": [r["seed"] for r in per_seed],
        "groups": groups,
        "episode_passes": passes,
        "mean_iterations": float(np.mean([c["iterations"] for r in per_seed for c in r["candidates"]])),
        "top1_evoked": float(np.mean([r["top1_evoked"] for r in per_seed])),
        "flipped_share": float(np.mean([c["flipped"] for c in successes])) if successes else 0.0,
        "candidates": per_seed[0]["candidates"],
        "episodes": per_seed[0]["episodes"],
        "heldout_episodes": per_seed[0]["heldout_episodes"],
        "heldout_seeds": per_seed[0]["heldout_seeds"],
    }


def contrasts(suite: Suite, table: dict, behaviours: list[str]) -> list[dict]:
    """X-neuron (the first unscreened X-neuron row on neurons) minus every Policy Dissection, random, secant and
    screened row; and each row on other units (X-feature, steering) minus every random-direction row, the control
    of its kind, and minus that X-neuron row: per behaviour, paired by seed, with bootstrap intervals."""
    pairs = []
    xs = [m for m in suite.methods if m.kind == "xneuron" and m.search == "bounded" and m.screen is None and m.units == "neurons"]
    if xs:
        others = [m for m in suite.methods if m.kind in ("dissect", "random") or (m.kind == "xneuron" and (m.search == "secant" or m.screen))]
        pairs += [(xs[0], other) for other in others]
    directions = [m for m in suite.methods if m.kind == "random" and m.units == "random"]
    on_units = [m for m in suite.methods if m.kind == "xneuron" and m.units != "neurons"]
    pairs += [(m, control) for m in on_units for control in directions]
    pairs += [(m, xs[0]) for m in on_units if xs]  # do other units locate better than the neurons themselves?
    rows = []
    for x, other in pairs:
        for b in behaviours:
            a_cell, b_cell = table[x.name][b], table[other.name][b]
            common = [s for s in a_cell["seeds"] if s in b_cell["seeds"]]
            ga = [a_cell["groups"][a_cell["seeds"].index(s)] for s in common]
            gb = [b_cell["groups"][b_cell["seeds"].index(s)] for s in common]
            ea, eb = (_passes_of(cell, common) for cell in (a_cell, b_cell))
            rows.append({"minuend": x.name, "subtrahend": other.name, "behaviour": b, "seeds": len(common)}
                        | bootstrap_difference(ga, gb, episodes_a=ea, episodes_b=eb))  # fmt: skip
    return rows


def unit_rows(suite: Suite) -> list[Method]:
    """The rows the units comparison reads: each unit kind's own w = 1 row on every seed (X-neuron, X-feature,
    steering vector) and its random control; none where the suite has no row on other units."""
    plain = [m for m in suite.methods if m.kind in ("xneuron", "random") and m.window == 1 and m.seeds == "all" and m.neurons == 1
             and m.search == "bounded" and not m.signed and m.normalize == "none" and m.screen is None]  # fmt: skip
    return plain if any(m.units != "neurons" for m in plain) else []


def units_summary(suite: Suite, behaviours: list[Target], stores: dict[tuple[int, str], Store], results: Store) -> list[dict]:
    """Per unit row (:func:`unit_rows`): its store's units and their Preference Factors (quartiles, pooled over the
    seeds), and how far its edits that evoke the behaviour on held-out episodes move the activations, ``|e| |v| / a``
    (``a`` the rollout's mean |activation|; a neuron's ``|v|`` is 1), pooled over behaviours and seeds."""
    rows = []
    for method in unit_rows(suite):
        factors, offsets, units = [], [], []
        for seed in method_seeds(suite, method):
            store = stores[(seed, variant(method))]
            names = unit_names(store)
            length = dict(zip(names, unit_lengths(store)))
            factors.append(store.read(INTERPRET, "preference_factor"))
            units.append(len(names))
            a = RolloutInfo.read(store).mean_abs_activation
            for b in behaviours:
                for c in results.group(locating_step(method, b, seed)).attrs["result"]["candidates"]:
                    if c["evoked"]:
                        offsets.append(abs(c["value"]) * length[c["neurons"][0]] / a)
        pf = np.concatenate(factors)
        rows.append({"method": method.name, "units": method.units, "per_seed": units, "preference_factor": np.percentile(pf, [25, 50, 75]).tolist(),
                     "evoking": len(offsets), "offset": np.percentile(offsets, [25, 50, 75]).tolist() if offsets else None})  # fmt: skip
    return rows


def _passes_of(cell: dict, seeds: list[int]) -> tuple[list, float] | None:
    """A cell's per-episode verdicts on the given seeds (``episode_passes``), or None where it has none."""
    if not cell.get("episode_passes"):
        return None
    matrices, share = cell["episode_passes"]
    return [matrices[cell["seeds"].index(s)] for s in seeds], share


def edit_text(candidate: dict) -> str:
    """``= v`` for an overwrite, ``+= e`` for one neuron, ``x s`` (s times each neuron's ê_n) for a set."""
    if candidate["mode"] == "set":
        return f"= {candidate['value'] + candidate['base']:.3g}"
    if len(candidate["neurons"]) > 1:
        return f"x {candidate['value']:.3g} of ê"
    return f"+= {candidate['value']:.3g}"
