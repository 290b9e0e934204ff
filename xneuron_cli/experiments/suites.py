"""``evaluate``: the paper's comparisons, rerun on any policy from a suite file (docs/evaluate.md).

A suite file names an env, a policy, a rollout, behaviours (target files with a ``success`` block) and
methods: Policy Dissection, and X-neuron with a window w and matching options. Each method gets its own
run store (``OUT/stores/<variant>``) made by the ordinary pipeline steps; then, for each behaviour, its
top candidates are fine-tuned alone with the same search budget and judged by the behaviour's criteria
(:mod:`~xneuron_cli.experiments.locating`: the locating success of the paper's Table II, and its fine-tuning
cost, Fig. 6). X-neuron's edit adds to the activation; Policy Dissection's overwrites it, as that method does.
A suite may also hold the control experiments (:mod:`~xneuron_cli.experiments.control`: shared control, Fig. 3;
the checkpoint course, Table I). Results go to the store ``OUT/results``, one group per (method, behaviour,
seed), so a rerun is a cache hit and a killed run resumes at the next group; the tables to ``OUT/results.md``
(:mod:`~xneuron_cli.experiments.tables`).
"""

from __future__ import annotations

import time
from pathlib import Path

from xneuron_cli.baselines.dissect import dissect
from xneuron_cli.config import (
    DirectionsConfig, DissectConfig, EvaluateRun, FeaturesConfig, InterveneConfig, Method, RolloutConfig, Suite, Target, default, load_target,
    read_model,
)  # fmt: skip
from xneuron_cli.errors import StaleStepError, XNeuronError, setting
from xneuron_cli.experiments.control import KINDS, course_paths, evaluate_control, is_course_step
from xneuron_cli.experiments.locating import contrasts, evaluate_locating, method_seeds, units_summary, variant
from xneuron_cli.experiments.tables import control_markdown, markdown, plot_results, units_markdown
from xneuron_cli.method.directions import directions
from xneuron_cli.method.features import features
from xneuron_cli.method.interpret import interpret
from xneuron_cli.method.intervene import intervene
from xneuron_cli.method.rollout import rollout
from xneuron_cli.sim.units import Progress, run_units
from xneuron_cli.store import Store, to_jsonable
from xneuron_cli.store.records import ROLLOUT, RolloutInfo


#: Seconds between refreshes of the consolidated metadata of a suite's stores: the results store holds one small
#: step per (method, behaviour, seed), hundreds in a suite, a variant store one locate step per behaviour, and a
#: refresh reads them all. Each store is refreshed once more when the suite ends (or fails).
CONSOLIDATE_EVERY = 20.0


def load_suite(path: str | Path) -> tuple[Suite, list[Target]]:
    """A suite file and its behaviours, each of which must say how success is judged."""
    path = Path(path)
    shape = "with env, policy, behaviours and methods; see examples/evaluate/"
    suite = read_model(path, Suite, "suite file", "see examples/evaluate/ for the format", shape)
    names = [m.name for m in suite.methods]
    if len(set(names)) != len(names):
        raise XNeuronError(f"{path}: two methods are both named {next(n for n in names if names.count(n) > 1)!r}; name each once")
    on_units = {m.name: m.units for m in suite.methods if m.units != "neurons"}
    for block in (suite.shared_control, suite.course):
        used = sorted(set(block.methods if block else []) & set(on_units))
        if used:
            raise XNeuronError(f"{path}: method {used[0]!r} edits {on_units[used[0]]}, but the control experiments steer with "
                               "neuron rows only; name another method in them")  # fmt: skip
    behaviours = [load_target(path.parent / b) for b in suite.behaviours]
    for b in behaviours:
        if b.success is None:
            raise XNeuronError(f"behaviour {b.name} has no success block, so evaluate cannot judge it; add one (docs/evaluate.md)")
    return suite, behaviours


def prepare(suite: Suite, behaviours: list[Target], out: Path, progress: Progress | None = None,
            stores: dict | None = None, update: bool = False) -> dict[tuple[int, str], Store]:  # fmt: skip
    """Every (rollout seed, variant) store the methods need, made (or found cached) by the ordinary pipeline steps.
    A screened X-neuron row's intervention is aimed at the ``behaviours`` (``InterveneConfig.screen_targets``).
    With ``update`` a store replaces the course's re-tunes made with other settings (results, not the stores' data).

    A seed's variant stores share one rollout: the first store records it, and each other store gets a copy of
    its rollout step (the same config gives the same arrays bit for bit), which ``rollout`` then finds cached."""
    stores = {} if stores is None else stores  # (rollout seed, variant) -> store, filled as they are made
    recorded: dict[int, Store] = {}  # each seed's first store
    for method in suite.methods:
        for seed in method_seeds(suite, method):
            key = (seed, variant(method))
            if key in stores:
                continue
            store = stores[key] = Store(out / "stores" / f"s{seed}" / key[1], replace_stale=is_course_step if update else False,
                                        consolidate_every=CONSOLIDATE_EVERY)  # fmt: skip
            if seed in recorded and not (store.path / ROLLOUT).exists():
                store.copy_step(recorded[seed], ROLLOUT)
            recorded.setdefault(seed, store)
            r = suite.rollout
            rollout(store, RolloutConfig(env=suite.env, env_kwargs=suite.env_kwargs, episodes=r.episodes, steps=r.steps, seed=seed),
                    suite.policy)  # fmt: skip
            if method.kind == "dissect":
                dissect(store, DissectConfig(faithful=method.faithful))
            else:
                window = 1 if method.kind == "random" else method.window
                screen = {"screen": method.screen, "screen_targets": behaviours} if method.screen else {}
                units = make_units(store, method, behaviours, suite.features)
                intervene(store, InterveneConfig(window=window, repeats=suite.repeats, seed=seed, normalize=method.normalize, units=units,
                                                 **screen))  # fmt: skip
                interpret(store)
            if progress:
                progress(1)
    return stores


def make_units(store: Store, method: Method, behaviours: list[Target], sae: FeaturesConfig) -> str:
    """The units a method's row edits, made in its store; returns ``InterveneConfig.units``. X-feature: the
    store's sparse-autoencoder features (``sae``: the suite's settings); steering: the behaviours' steering
    vectors; random directions: ``DirectionsConfig``'s default count and norm per layer."""
    if method.units == "features":
        features(store, sae)
        return "features"
    if method.units == "steering":
        directions(store, DirectionsConfig(kind="steering", targets=behaviours))
        return "directions"
    if method.units == "random":
        directions(store, DirectionsConfig(kind="random", seed=method.random_seed))
        return "directions"
    return "neurons"


# -- the whole suite -----------------------------------------------------------------------------------


def evaluate(
    suite_path: str | Path, out: str | Path, force: bool = False, progress: Progress | None = None, smoke: bool = False,
    update: bool = False,
) -> dict:
    """Run a suite into ``out`` (variant stores, the results store, ``results.md`` and PNG plots).

    ``smoke`` runs the same suite at the sizes of :func:`reduced`, to check quickly that every table fills.
    A result cached with other settings is refused, unless ``update`` (recompute just those) or ``force`` (recompute
    every result).
    """
    try:
        return _evaluate(suite_path, Path(out), force, progress, smoke, update)
    except StaleStepError as exc:
        if Path(exc.path) == Path(out) / "results":
            raise XNeuronError(f"result {exc.step} of {exc.path} was computed with other settings ({exc.diff}); pass {setting('update', True)} "
                               f"to recompute the results whose settings changed, or {setting('force', True)} to recompute them all") from None  # fmt: skip
        raise XNeuronError(f"{exc.path} was made with other settings ({exc.diff}); delete it (or use another {setting('out_dir', python='out')}) "
                           "to make it again with the suite's") from None  # fmt: skip


def _evaluate(suite_path: str | Path, out: Path, force: bool, progress: Progress | None, smoke: bool, update: bool) -> dict:
    suite, behaviours = load_suite(suite_path)
    if smoke:
        suite = reduced(suite)
    started = time.perf_counter()
    stores: dict[tuple[int, str], Store] = {}
    results = Store(out / "results", replace_stale=update, consolidate_every=CONSOLIDATE_EVERY)
    try:
        prepare(suite, behaviours, out, progress, stores, update)
        table = evaluate_locating(suite, behaviours, stores, results, force, progress)
        first = {variant: store for (seed, variant), store in stores.items() if seed == suite.rollout.all_seeds[0]}
        video = out / "img" / f"{suite.name}-course.mp4"
        control = {kind: evaluate_control(suite, kind, first, table, results, force, video, behaviours) for kind in KINDS}
    finally:
        for store in [*stores.values(), results]:
            store.consolidate_pending()
    neurons = len(RolloutInfo.read(next(iter(stores.values()))).neuron_names)
    diffs = contrasts(suite, table, [b.name for b in behaviours])
    paths = course_paths(results, control["course"]) if control["course"] else None
    images = plot_results(suite, behaviours, table, out / "img", control["shared_control"], control["course"], paths)
    seconds = time.perf_counter() - started
    units = units_summary(suite, behaviours, stores, results)
    text = markdown(suite, behaviours, table, neurons, images, out, diffs) + units_markdown(suite, units) + control_markdown(suite, control)
    videos = [video] if control["course"] and video.exists() and suite.course and suite.course.video else []
    for v in videos:
        text += f"A course episode of {suite.course.video}, filmed: [{v.name}]({v.relative_to(out).as_posix()}).\n"
    (out / "results.md").write_text(text)
    summary = {"suite": suite.name, "neurons": neurons, "locating": table, "contrasts": diffs, "units": units, "images": [str(p) for p in images],
               "videos": [str(v) for v in videos], "out": str(out), "seconds": round(seconds, 1),
               "replaced": results.replaced}  # fmt: skip
    return to_jsonable(summary | {k: v for k, v in control.items() if v is not None})


def evaluate_suites(suite_paths: list[Path], out: Path, force: bool = False, progress: Progress | None = None, smoke: bool = False,
                    update: bool = False, jobs: int = default(EvaluateRun, "jobs")) -> list[dict]:  # fmt: skip
    """:func:`evaluate` of every suite into ``out/<name>`` (``-smoke`` with ``smoke``), their summaries in order.

    ``jobs`` > 1 runs that many suites at once, each in its own process (``progress`` then counts whole
    suites): much of a suite runs on one core (store writes, small branch batches, judging), so two suites
    on two cores overlap. Each suite's results are the same as when it runs alone."""
    names = [load_suite(p)[0].name + ("-smoke" if smoke else "") for p in suite_paths]  # every suite checked first
    units = [(k, str(p), n, force, smoke, update) for k, (p, n) in enumerate(zip(suite_paths, names))]
    if jobs <= 1 or len(units) == 1:
        return [evaluate(p, out / n, force, progress, smoke, update) for _, p, n, *_ in units]
    done = {}
    for k, summary in run_units(_suite_unit, str(out), units, jobs):
        done[k] = summary
        if progress:
            progress(1)
    return [done[k] for k in range(len(units))]


def _suite_unit(out: str, unit: tuple) -> tuple[int, dict]:
    """One suite of :func:`evaluate_suites` as a work unit (any process)."""
    k, path, name, force, smoke, update = unit
    return k, evaluate(path, Path(out) / name, force, None, smoke, update)


def reduced(suite: Suite) -> Suite:
    """The suite at smoke-test sizes: 2 short episodes, 1 moment each, 2 candidates on 1 episode judged on 1
    held-out one, 4 search rounds, 2 rollout seeds (so every interval fills); shared control at densities 0 and 6
    and the course, 1 episode of 150 steps each, its re-tunes down 2 candidates."""
    steps = min(suite.rollout.steps, 100)
    edit = suite.edit.model_copy(
        update={"start": min(suite.edit.start, steps // 2), "episodes": 1, "heldout": 1, "max_iterations": min(suite.edit.max_iterations, 4)}
    )
    seeds = suite.rollout.all_seeds[:2]
    rollout_ = suite.rollout.model_copy(update={"episodes": min(suite.rollout.episodes, 2), "steps": steps, "seeds": seeds})
    methods = [m.model_copy(update={"draws": min(m.draws, 2)}) for m in suite.methods]
    control = {}
    if suite.shared_control:
        control["shared_control"] = suite.shared_control.model_copy(update={"densities": [0, 6], "episodes": 1, "max_steps": 150})
    if suite.course:
        tune = suite.course.tune and suite.course.tune.model_copy(update={"candidates": min(suite.course.tune.candidates, 2)})
        control["course"] = suite.course.model_copy(update={"episodes": 1, "max_steps": 150, "tune": tune})
    sizes = {"name": suite.name + "-smoke", "rollout": rollout_, "repeats": 1, "top": min(suite.top, 2), "edit": edit, "methods": methods}
    return suite.model_copy(update=sizes | control)
