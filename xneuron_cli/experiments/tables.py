"""A suite's tables as Markdown (``results.md``, and several suites' into one file with their plots), its figures, and
the check that every cell filled (``evaluate --check``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from xneuron_cli.config import Course, Method, Suite, Target
from xneuron_cli.errors import XNeuronError, setting
from xneuron_cli.experiments.locating import edit_text
from xneuron_cli.experiments.stats import bootstrap_mean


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
                raise XNeuronError(f"suite {summary['suite']}: the table has no result for {method} on {b}; rerun it with {setting('force', True)}")
    for row in summary.get("contrasts", []):
        if not all(np.isfinite(row[k]) for k in ("mean", "low", "high")):
            raise XNeuronError(f"suite {summary['suite']}: the contrast {row['minuend']} - {row['subtrahend']} on {row['behaviour']} is empty")
    for kind, keys in (("shared_control", DRIVE_KEYS), ("course", COURSE_KEYS)):
        rows = summary.get(kind)
        if rows is not None and (not rows or any(r.get(k) is None for r in rows for k in keys)):
            raise XNeuronError(f"suite {summary['suite']}: the {kind} table has an empty cell; rerun it with {setting('force', True)}")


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


def _interval_text(mean: float, interval: dict, spec: str) -> str:
    """``mean [low, high]``, each in the format ``spec``."""
    return f"{mean:{spec}} [{interval['low']:{spec}}, {interval['high']:{spec}}]"


def _cell(result: dict, paper: float | None) -> str:
    """``mean [low, high]``, the paper's figure in parentheses where the suite gives it."""
    text = _interval_text(result["success_rate"], result["interval"], ".2f")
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
        "mean over seeds and candidates, with a 95% bootstrap interval that resamples seeds, candidates within a seed and "
        "the seed's held-out episodes (each candidate judged again on the drawn episodes). "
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
            "Differences of success rate, the first X-neuron row minus each control"
            + (", and each row on other units minus the random directions and minus that X-neuron row"
               if any(m.units != "neurons" and m.kind == "xneuron" for m in suite.methods) else "")
            + " (paired by rollout seed and held-out episode draw; mean and 95% bootstrap interval; an interval above 0 "
            "means the first row named is better):",
            "",
            "| difference | " + " | ".join(names) + " |",
            "| --- | " + " | ".join("---:" for _ in names) + " |",
        ]
        for pair in dict.fromkeys((d["minuend"], d["subtrahend"]) for d in diffs):
            cells = {d["behaviour"]: d for d in diffs if (d["minuend"], d["subtrahend"]) == pair}
            lines.append(f"| {pair[0]} − {pair[1]} | " + " | ".join(
                _interval_text(cells[b]["mean"], cells[b], "+.2f") for b in names) + " |")  # fmt: skip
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
                f"| {_method_label(method)} | {b} | {', '.join(c['neurons'])} | {edit_text(c)} | {c['bound']:.3g} | {c['status']}, "
                f"{c['iterations']} rounds | {c['share']:.2f} | {held} | {c['side_effect']:.3f} | {c['episodes_passed']}/{cell['heldout_episodes']} |"
            )
    lines += [""] + [f"![{p.stem}]({p.relative_to(out).as_posix()})" for p in images] + [""]
    return "\n".join(lines)


def units_markdown(suite: Suite, rows: list[dict]) -> str:
    """The units comparison (``locating.units_summary``): how selective each kind of unit is, and how large its
    working edits are; empty where the suite has no row on other units."""
    if not rows:
        return ""
    lines = [
        f"### {suite.name}: the units compared",
        "",
        "Each w = 1 row's units (neurons, sparse-autoencoder features, the behaviours' steering vectors, random "
        "directions): how many per rollout seed, the quartiles of their Preference Factor (interpret's PF, pooled over "
        "the seeds; Eq. 4: 1 when one attribute takes all of a unit's effect, 0 when every attribute shares it alike, "
        "so higher is more selective), and, for its candidates that evoke the behaviour "
        "on the held-out episodes, how far the edit moves the activations, |e| |v| / a (a: the rollout's mean "
        "|activation|; |v| = 1 for a neuron), quartiles over behaviours and seeds.",
        "",
        "| row | units | units per seed | Preference Factor, median [q25, q75] | evoking edits | offset \|e v\| / a, median [q25, q75] |",
        "| --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        q = r["preference_factor"]
        offset = "—" if r["offset"] is None else f"{r['offset'][1]:.3g} [{r['offset'][0]:.3g}, {r['offset'][2]:.3g}]"
        per_seed = f"{min(r['per_seed'])}" + (f"-{max(r['per_seed'])}" if max(r["per_seed"]) != min(r["per_seed"]) else "")
        lines.append(f"| {r['method']} | {r['units']} | {per_seed} | {q[1]:.2f} [{q[0]:.2f}, {q[2]:.2f}] | {r['evoking']} | {offset} |")
    return "\n".join(lines) + "\n\n"


def _flipped(row: dict, names: list[str]) -> str:
    """The share of a row's successes (over behaviours) whose edit has the sign opposite to the located one."""
    shares = [(row[b]["flipped_share"], sum(sum(g) for g in row[b]["groups"])) for b in names]
    total = sum(n for _, n in shares)
    return "—" if not total else f"{sum(f * n for f, n in shares) / total:.2f}"


def plot_results(suite: Suite, behaviours: list[Target], table: dict, out_dir: Path, shared: list[dict] | None = None,
                 course_rows: list[dict] | None = None, course_paths: list[np.ndarray] | None = None) -> list[Path]:  # fmt: skip
    from xneuron_cli.outputs.plots import cost_plot, course_plot, locating_plot, shared_control_plot

    names = [b.name for b in behaviours]
    paths = [locating_plot([m.name for m in suite.methods], names, table, out_dir / f"{suite.name}-locating.png")]
    windows = [m for m in suite.methods if m.kind == "xneuron" and m.neurons == 1 and not m.signed and m.normalize == "none"
               and m.search == "bounded"]  # fmt: skip
    if len({m.window for m in windows}) > 1:
        paths.append(cost_plot([(m.window, m.name) for m in windows], names, table, out_dir / f"{suite.name}-cost.png"))
    if shared:
        paths.append(shared_control_plot(shared, out_dir / f"{suite.name}-shared-control.png"))
    if course_rows and course_paths:
        course = suite.course or Course(methods=["-"], commands={"-": "-"})
        paths.append(course_plot(course_rows, course_paths, course.checkpoints, course.radius, out_dir / f"{suite.name}-course.png"))
    return paths


def course_intervals(row: dict, original: dict | None) -> tuple[str, str, str]:
    """A course row's checkpoints passed and success rate with their bootstrap intervals over its episodes, and its
    checkpoints minus the original's, paired by episode (the same seeds): why a paired difference is the test, the
    episodes' courses vary more between seeds than between the methods on one seed."""
    episodes = row["per_episode"]
    passed = bootstrap_mean([[e["checkpoints"] for e in episodes]])
    success = bootstrap_mean([[float(e["success"]) for e in episodes]])
    versus = "-"
    if original is not None and row is not original:
        base = {e["seed"]: e["checkpoints"] for e in original["per_episode"]}
        diff = bootstrap_mean([[e["checkpoints"] - base[e["seed"]] for e in episodes]])
        versus = _interval_text(diff["mean"], diff, "+.1f")
    return _interval_text(passed["mean"], passed, ".1f"), _interval_text(success["mean"], success, ".2f"), versus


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
            f"A scripted commander (xneuron_cli/experiments/commanders.py) stands in for the human driver and issues "
            f"{', '.join(block.commands)}; each method turns them into its own neuron edits (its chosen candidate per "
            f"behaviour above: the best-ranked one that evoked it). The original policy gets no commands. "
            f"{block.obstacles} obstacles per episode; "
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
        block = suite.course
        held = "held while the bearing error asks for them (sustained edits re-tuned on steps "
        held += f"{block.tune.start}+ of the rollout)" if block and block.tune else ""
        lines += [
            f"## {suite.name}: checkpoint course (Table I)",
            "",
            f"A scripted commander steers toward the next of {rows[0]['checkpoints_total']} checkpoints by the bearing error "
            "to it (xneuron_cli/experiments/commanders.py): with graded turns "
            + (held if held else "pulsed for their hold")
            + "; a PID row overwrites the method's turning neuron with a heading-error PID every step, as Policy "
            "Dissection's tracking experiment does; the original policy gets no commands. Means over "
            f"{_count(rows[0]['episodes'], 'episode')} (the same seeds for every method), with 95% bootstrap intervals "
            "over the episodes; against the original: each episode's checkpoints minus the original's on the same seed "
            "(an interval above 0: the row passes more); distance is the torso's path length.",
            "",
            "| method | checkpoints passed | against the original | success rate | falls | distance (m) | episode reward | commands issued |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        original = next((r for r in rows if r["method"] == "original"), None)
        for r in rows:
            passed, success, versus = course_intervals(r, original)
            lines.append(
                f"| {r['method']} | {passed} / {r['checkpoints_total']} | {versus} | {success} | {r['falls']}/{r['episodes']} | "
                f"{r['distance']:.2f} | {r['reward']:.1f} | {r['commands']:.1f} |"
            )
        lines.append("")
    return "\n".join(lines)
