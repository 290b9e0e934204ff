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

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from xneuron_cli.config import Method, Success, Suite, Target, load_target, read_model
from xneuron_cli.control import CommandsFile, assign_keys
from xneuron_cli.dissect import dissect, nearest
from xneuron_cli.edit import EditRunner, Evaluation, best_of, fine_tune, search_scale, search_value, share
from xneuron_cli.errors import XNeuronError
from xneuron_cli.interpret import attribute_scale, interpret
from xneuron_cli.intervene import DEFAULT_MAGNITUDE_FACTOR, branch, intervene
from xneuron_cli.locate import locate, target_vector
from xneuron_cli.rollout import rollout
from xneuron_cli.session import Progress, open_from_store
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
        change = edited[:, m] - baseline[:, m]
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


class MethodRunner(EditRunner):
    """An :class:`EditRunner` that also overwrites (Policy Dissection) and records failures for judging.

    With ``base`` set, value u overwrites the neuron with ``base + u`` (u = 0 is its mean activation);
    otherwise u · direction is added, as X-neuron's edit does.
    """

    base: np.ndarray | None = None

    def run(self, value: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """Edited attributes ``(E, steps, M)`` with the edit on for ``duration`` steps, and failures ``(E, steps)``."""
        offset, overwrite = None, None
        if self.base is None:
            offset = (self.direction * value).astype(np.float32)
        else:
            overwrite = np.where(self.direction != 0, self.base + value * self.direction, np.nan).astype(np.float32)
        traces, failures = [], []
        for snapshot in self.snapshots:
            failed = np.zeros(steps, bool)
            out, _ = branch(self.env, self.policy, snapshot, offset, steps, True, self.duration, overwrite, failed)
            traces.append(out)
            failures.append(failed)
        return np.stack(traces), np.stack(failures)

    def __call__(self, value: float) -> Evaluation:
        traces, failures = self.run(value, self.duration)
        return Evaluation(value, (traces - self.baselines).mean(axis=(0, 1)), traces, int(failures.any(axis=1).sum()))


@dataclass
class Candidate:
    neurons: list[int]
    direction: np.ndarray  # (N,) per unit of the searched value
    sign: int = 1


def _variant(method: Method) -> str:
    if method.kind == "dissect":
        return "dissect"
    return f"w{method.window}" + ("-std" if method.normalize == "std" else "")


def _located_name(behaviour: Target, method: Method) -> str:
    suffix = (".signed" if method.signed else "") + (f".k{method.neurons}" if method.neurons > 1 else "")
    return behaviour.name + suffix


def prepare(suite: Suite, out: Path, progress: Progress | None = None) -> dict[str, Store]:
    """Every variant store the methods need, made (or found cached) by the ordinary pipeline steps."""
    stores: dict[str, Store] = {}
    for method in suite.methods:
        key = _variant(method)
        if key in stores:
            continue
        store = Store(out / "stores" / key)
        r = suite.rollout
        rollout(store, suite.env, suite.policy, r.episodes, r.steps, seed=r.seed, env_kwargs=suite.env_kwargs)
        if method.kind == "dissect":
            dissect(store)
        else:
            intervene(store, window=method.window, repeats=suite.repeats, seed=r.seed, normalize=method.normalize)
            interpret(store)
        stores[key] = store
        if progress:
            progress(1)
    return stores


def candidates(store: Store, method: Method, behaviour: Target, top: int) -> list[Candidate]:
    """The method's top candidates for the behaviour, each with its edit direction."""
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
    named = behaviour.model_copy(update={"name": _located_name(behaviour, method)})
    ranked, _ = locate(store, named, top=top, signed=method.signed, neurons=method.neurons)
    if method.neurons > 1:
        members = ranked["set"]["neurons"]
        magnitude = store.group("intervene").attrs["magnitude"]
        direction = np.zeros(n)
        for member in members:
            direction[member["index"]] = magnitude * member["coefficient"]
        return [Candidate([m["index"] for m in members], direction)]
    return [Candidate([c["index"]], _one_hot(n, c["index"]), c.get("sign", 1)) for c in ranked["candidates"]]


def _one_hot(n: int, j: int) -> np.ndarray:
    v = np.zeros(n)
    v[int(j)] = 1.0
    return v


def try_candidate(
    store: Store, runner: MethodRunner, method: Method, behaviour: Target, cand: Candidate, suite: Suite, std: np.ndarray
) -> dict:
    """Fine-tune one candidate's edit value, then judge the behaviour with it on every evaluation episode.

    ``std``: the rollout's per-attribute standard deviation, the unit of the reported side effect.
    """
    roll = store.group("rollout")
    names = roll.attrs["attribute_names"]
    vector = target_vector(behaviour, names, roll.attrs["config"]["env"])
    budget = suite.edit.max_iterations, suite.edit.tolerance
    runner.direction = cand.direction
    if method.kind == "dissect":
        magnitude = DEFAULT_MAGNITUDE_FACTOR * roll.attrs["mean_abs_activation"]
        history = fine_tune(runner, vector, cand.sign * magnitude, *budget)
    elif method.neurons > 1:
        history, _ = search_scale(runner, vector, *budget, None)
    else:
        history, _ = search_value(store, runner, vector, cand.neurons[0], None, *budget, None, cand.sign)
    best = best_of(history, vector)
    success = behaviour.success
    steps = success.steps or suite.edit.duration
    edited, failed = runner.run(best.value, max(steps, suite.edit.duration))
    start = runner.start
    baseline = np.stack([roll["attributes"][s, start : start + steps] for s in runner.episodes])
    passed = [passes(edited[e, :steps], baseline[e], failed[e], success, names) for e in range(len(edited))]
    unnamed = [m for m, a in enumerate(names) if a not in behaviour.delta]
    side = float(np.mean(np.abs(best.change[unnamed]) / std[unnamed])) if unnamed else 0.0
    return {
        "neurons": [roll.attrs["neuron_names"][j] for j in cand.neurons],
        "sign": cand.sign,
        "value": best.value,
        "mode": "set" if method.kind == "dissect" else "add",
        "base": float(runner.base[cand.neurons[0]]) if runner.base is not None else None,
        "iterations": len(history),
        "share": share(best.change, vector),
        "side_effect": side,
        "episodes_passed": int(sum(passed)),
        "evoked": bool(np.mean(passed) >= success.episodes_share),
    }


def evaluate_locating(
    suite: Suite, behaviours: list[Target], stores: dict[str, Store], results: Store, force: bool = False, progress: Progress | None = None
) -> dict[str, dict[str, dict]]:
    """``{method: {behaviour: result}}``; each (method, behaviour) is one cached group of ``results``."""
    table: dict[str, dict[str, dict]] = {}
    for method in suite.methods:
        store = stores[_variant(method)]
        made = store.group("rollout").attrs["config"]
        upstream = store.group("dissect" if method.kind == "dissect" else "interpret").attrs["config"]
        for behaviour in behaviours:
            check_criteria(behaviour.success, store.group("rollout").attrs["attribute_names"], behaviour.name)
            step = f"locating/{method.name}/{behaviour.name}"
            config = {
                "method": method.model_dump(), "behaviour": behaviour.model_dump(), "edit": suite.edit.model_dump(),
                "top": suite.top, "rollout": made, "upstream": upstream,
            }  # fmt: skip
            with results.writing(step):
                _, status = results.begin(step, to_jsonable(config), force)
                if status != "cached":
                    result = _locate_and_try(store, method, behaviour, suite)
                    results.complete(step, result=to_jsonable(result))
            table.setdefault(method.name, {})[behaviour.name] = results.group(step).attrs["result"]
            if progress:
                progress(1)
    return table


def _locate_and_try(store: Store, method: Method, behaviour: Target, suite: Suite) -> dict:
    roll = store.group("rollout")
    steps, lengths = roll.attrs["config"]["steps"], roll["length"][:]
    e = suite.edit
    judged = max(e.duration, behaviour.success.steps or e.duration)
    if e.start + judged > steps:
        raise XNeuronError(f"suite edit start {e.start} + {judged} judged steps runs past the {steps}-step episodes; shorten them")
    usable = [s for s in range(len(lengths)) if lengths[s] >= e.start + judged][: e.episodes]
    if not usable:
        raise XNeuronError(f"no recorded episode lasts {e.start + judged} steps; use an earlier edit start in the suite")
    env, policy = open_from_store(store)
    try:
        runner = MethodRunner(env, policy, roll, usable, e.start, e.duration, np.zeros(policy.n_neurons))
        if method.kind == "dissect":
            runner.base = np.nanmean(roll["activations"][:].reshape(-1, policy.n_neurons), axis=0).astype(np.float64)
        std = attribute_scale(roll["attributes"][:], "std")  # once: every candidate's side effect is in these units
        tried = [try_candidate(store, runner, method, behaviour, c, suite, std) for c in candidates(store, method, behaviour, suite.top)]
    finally:
        env.close()
    return {
        "candidates": tried,
        "success_rate": float(np.mean([c["evoked"] for c in tried])),
        "top1_evoked": tried[0]["evoked"],
        "mean_iterations": float(np.mean([c["iterations"] for c in tried])),
        "episodes": len(usable),
    }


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
    stores = prepare(suite, out, progress)
    results = Store(out / "results")
    table = evaluate_locating(suite, behaviours, stores, results, force, progress)
    control = {kind: evaluate_control(suite, kind, stores, table, results, force) for kind in ("shared_control", "course")}
    neurons = len(next(iter(stores.values())).group("rollout").attrs["neuron_names"])
    images = plot_results(suite, behaviours, table, out / "img", control["shared_control"])
    text = markdown(suite, behaviours, table, neurons, images, out) + control_markdown(suite, control)
    (out / "results.md").write_text(text)
    summary = {"suite": suite.name, "neurons": neurons, "locating": table, "images": [str(p) for p in images], "out": str(out)}
    return to_jsonable(summary | {k: v for k, v in control.items() if v is not None})


def reduced(suite: Suite) -> Suite:
    """The suite at smoke-test sizes: 2 short episodes, 1 moment each, 2 candidates on 1 episode, 4 evaluations;
    shared control at densities 0 and 6 and the course, 1 episode of 150 steps each."""
    steps = min(suite.rollout.steps, 100)
    edit = suite.edit.model_copy(
        update={"start": min(suite.edit.start, steps // 2), "episodes": 1, "max_iterations": min(suite.edit.max_iterations, 4)}
    )
    rollout_ = suite.rollout.model_copy(update={"episodes": min(suite.rollout.episodes, 2), "steps": steps})
    control = {}
    if suite.shared_control:
        control["shared_control"] = suite.shared_control | {"densities": [0, 6], "episodes": 1, "max_steps": 150}
    if suite.course:
        control["course"] = suite.course | {"episodes": 1, "max_steps": 150}
    sizes = {"name": suite.name + "-smoke", "rollout": rollout_, "repeats": 1, "top": min(suite.top, 2), "edit": edit}
    return suite.model_copy(update=sizes | control)


def check_filled(summary: dict) -> None:
    """Refuse a summary with an empty cell: every method needs a result for every behaviour, with candidates."""
    table = summary["locating"]
    behaviours = set().union(*(row.keys() for row in table.values()))
    for method, row in table.items():
        for b in behaviours:
            cell = row.get(b)
            if not cell or not cell["candidates"] or not np.isfinite(cell["success_rate"]) or not np.isfinite(cell["mean_iterations"]):
                raise XNeuronError(f"suite {summary['suite']}: the table has no result for {method} on {b}; rerun it with --force")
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
        for image in map(Path, summary["images"]):
            (images / image.name).write_bytes(image.read_bytes())
            section = section.replace(f"]({image.relative_to(summary['out']).as_posix()})", f"](img/results/{image.name})")
        parts.append(section)
    path.write_text("\n".join(parts))
    return path


def _cell(result: dict, paper: float | None) -> str:
    text = f"{result['success_rate']:.2f}"
    return text + (f" ({paper:.1f})" if paper is not None else "")


def markdown(suite: Suite, behaviours: list[Target], table: dict, neurons: int, images: list[Path], out: Path) -> str:
    """The suite's tables as Markdown; the paper's figures, where the suite gives them, in parentheses."""
    names = [b.name for b in behaviours]
    r, e = suite.rollout, suite.edit
    lines = [
        f"## {suite.name}: locating success (Table II) and fine-tuning cost (Fig. 6)",
        "",
        f"`{suite.policy}` on `{suite.env}` ({neurons} neurons). Rollout: {r.episodes} episodes x {r.steps} steps, seed "
        f"{r.seed}; {suite.repeats} intervention moments per episode. Each method's top {suite.top} candidates per behaviour "
        f"are fine-tuned alone (at most {e.max_iterations} closed-loop evaluations, tolerance {e.tolerance}) on the same "
        f"{e.episodes} recorded episodes, edited from step {e.start} for {e.duration} steps, and judged by the "
        "behaviour's success criteria. Success rate: the share of candidates that evoke the behaviour (a K-neuron row "
        "has one candidate, the set locate fits)"
        + (" (the paper's figure in parentheses)." if suite.paper else "."),
        "",
        "| method | " + " | ".join(names) + " | mean iterations |",
        "| --- | " + " | ".join("---:" for _ in names) + " | ---: |",
    ]
    for method in suite.methods:
        row, paper = table[method.name], (suite.paper or {}).get(method.name, {})
        iterations = np.mean([row[b]["mean_iterations"] for b in names])
        lines.append(f"| {method.name} | " + " | ".join(_cell(row[b], paper.get(b)) for b in names) + f" | {iterations:.2f} |")
    lines += [
        "",
        "Per method, over the behaviours: the mean success rate, how many behaviours its top-1 candidate evokes, the mean "
        "search iterations and the mean side effect of its top-1 candidates (mean |change| of the attributes the target "
        "does not name, in rollout standard deviations):",
        "",
        "| method | mean success rate | top-1 evokes | mean iterations | top-1 side effect |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for method in suite.methods:
        cells = [table[method.name][b] for b in names]
        lines.append(
            f"| {method.name} | {np.mean([c['success_rate'] for c in cells]):.2f} | {sum(c['top1_evoked'] for c in cells)}/{len(cells)} | "
            f"{np.mean([c['mean_iterations'] for c in cells]):.2f} | {np.mean([c['candidates'][0]['side_effect'] for c in cells]):.2f} |"
        )
    lines += ["", "Top-1 candidate of each method (side effect: mean |change| of the attributes the target does not name, in rollout std units):", ""]
    lines += ["| method | behaviour | neurons | edit | iterations | share of target | side effect | episodes passed |", "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    for method in suite.methods:
        for b in names:
            c, episodes = table[method.name][b]["candidates"][0], table[method.name][b]["episodes"]
            lines.append(
                f"| {method.name} | {b} | {', '.join(c['neurons'])} | {_edit_text(c)} | {c['iterations']} | {c['share']:.2f} | "
                f"{c['side_effect']:.3f} | {c['episodes_passed']}/{episodes} |"
            )
    lines += [""] + [f"![{p.stem}]({p.relative_to(out).as_posix()})" for p in images] + [""]
    return "\n".join(lines)


def _edit_text(candidate: dict) -> str:
    """``= v`` for an overwrite, ``+= e`` for one neuron, ``x s`` (s times each neuron's ê_n) for a set."""
    if candidate["mode"] == "set":
        return f"= {candidate['value'] + candidate['base']:.3g}"
    if len(candidate["neurons"]) > 1:
        return f"x {candidate['value']:.3g} of ê"
    return f"+= {candidate['value']:.3g}"


def plot_results(suite: Suite, behaviours: list[Target], table: dict, out_dir: Path, shared: list[dict] | None = None) -> list[Path]:
    from xneuron_cli.plots import cost_plot, locating_plot, shared_control_plot

    names = [b.name for b in behaviours]
    paths = [locating_plot([m.name for m in suite.methods], names, table, out_dir / f"{suite.name}-locating.png")]
    windows = [m for m in suite.methods if m.kind == "xneuron" and m.neurons == 1 and not m.signed and m.normalize == "none"]
    if len({m.window for m in windows}) > 1:
        paths.append(cost_plot([(m.window, m.name) for m in windows], names, table, out_dir / f"{suite.name}-cost.png"))
    if shared:
        paths.append(shared_control_plot(shared, out_dir / f"{suite.name}-shared-control.png"))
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
        lines += [
            f"## {suite.name}: checkpoint course (Table I)",
            "",
            f"A scripted commander steers toward the next of {rows[0]['checkpoints_total']} checkpoints with the methods' "
            "turn edits (xneuron_cli/shared_control.py); the original policy gets no commands. Means over "
            f"{_count(rows[0]['episodes'], 'episode')} (the same seeds for every method).",
            "",
            "| method | checkpoints passed | success rate | distance (m) | episode reward | falls | commands issued |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for r in rows:
            lines.append(
                f"| {r['method']} | {r['checkpoints']:.1f} / {r['checkpoints_total']} | {r['success_rate']:.2f} | {r['distance']:.2f} | "
                f"{r['reward']:.1f} | {r['falls']}/{r['episodes']} | {r['commands']:.1f} |"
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


def _control_methods(suite: Suite, block: dict, stores: dict[str, Store], table: dict) -> tuple[dict, dict]:
    """``(methods for shared_control, the rest of the block as kwargs)``: the original policy first."""
    kwargs = dict(block)
    wanted, names = kwargs.pop("methods", None), kwargs.pop("commands", None)
    if not wanted or not names:
        raise XNeuronError(f"suite {suite.name}: shared_control and course need methods: [...] and commands: {{command: behaviour}}")
    by_name = {m.name: m for m in suite.methods}
    methods: dict[str, CommandsFile | None] = {"original": None}
    for name in wanted:
        if name not in by_name:
            raise XNeuronError(f"suite {suite.name}: shared control names method {name!r}, which is not among the suite's methods")
        methods[name] = method_commands(suite, by_name[name], stores[_variant(by_name[name])], table, names)
    return methods, kwargs


def evaluate_control(
    suite: Suite, kind: str, stores: dict[str, Store], table: dict, results: Store, force: bool = False
) -> list[dict] | None:
    """Rows of ``shared_control.drive`` (kind ``shared_control``) or ``course`` (kind ``course``), cached in ``results``."""
    from xneuron_cli import shared_control

    block = getattr(suite, kind)
    if block is None:
        return None
    methods, kwargs = _control_methods(suite, block, stores, table)
    run = shared_control.drive if kind == "shared_control" else shared_control.course
    config = {"block": block, "commands": {k: v.model_dump() if v else None for k, v in methods.items()}, "policy": suite.policy}
    with results.writing(kind):
        _, status = results.begin(kind, to_jsonable(config), force)
        if status != "cached":
            try:
                rows = run(suite.policy, methods, **kwargs)
            except TypeError as exc:
                raise XNeuronError(f"suite {suite.name}: bad {kind} option: {exc}") from None
            results.complete(kind, rows=to_jsonable(rows))
    return results.group(kind).attrs["rows"]
