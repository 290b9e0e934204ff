"""The ``xneuron`` command line: thin commands that parse flags, call the library and print.

Every command's work is a plain function in its pipeline module (``xneuron_cli.rollout.rollout`` and so on);
tests call those directly.
"""

from __future__ import annotations

import json
import os
import sys
import warnings
from contextlib import contextmanager
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from xneuron_cli.errors import XNeuronError

app = typer.Typer(
    add_completion=True,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
    help="Interpret, locate and edit the neurons of a trained RL policy (the X-neuron method).",
)


def _version(value: bool) -> None:
    if value:
        from xneuron_cli import __version__

        out.print(f"xneuron {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[Optional[bool], typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")] = None,
) -> None:
    """Interpret, locate and edit the neurons of a trained RL policy (the X-neuron method)."""
out = Console()
err = Console(stderr=True)

class Normalize(str, Enum):
    none = "none"
    std = "std"


class Estimator(str, Enum):
    paper = "paper"
    projected = "projected"


class Algo(str, Enum):
    ppo = "ppo"
    sac = "sac"


#: Where the steps read and write when no --store is given: each finds the one the step before it wrote.
DEFAULT_STORE = Path("xneuron.zarr")
StoreOpt = Annotated[Path, typer.Option("--store", help="Run store (a zarr directory); default ./xneuron.zarr.")]
ForceOpt = Annotated[bool, typer.Option("--force", help="Replace this step (and the steps after it) if its config differs.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print the result as JSON for scripts.")]
WorkersOpt = Annotated[
    Optional[int], typer.Option("--workers", help="Local worker processes (default: 1 for MuJoCo envs, whose branches use every core in threads; else the number of cores).", min=1)
]
SchedulerOpt = Annotated[
    Optional[str], typer.Option("--scheduler", help="Run the work units on a Dask scheduler, e.g. tcp://127.0.0.1:8786.")
]
TlsCaOpt = Annotated[Optional[Path], typer.Option("--tls-ca-file", help="With a tls:// scheduler: the CA certificate (PEM).")]
TlsCertOpt = Annotated[Optional[Path], typer.Option("--tls-cert", help="With a tls:// scheduler: this client's certificate (PEM).")]
TlsKeyOpt = Annotated[Optional[Path], typer.Option("--tls-key", help="With a tls:// scheduler: this client's private key (PEM).")]
PlotDirOpt = Annotated[
    Optional[Path], typer.Option("--plot-dir", help="Write radar charts of the top neurons and a heat map (PNG) into DIR.")
]
VideoOpt = Annotated[
    Optional[Path],
    typer.Option("--video", help="Write an mp4 to FILE.mp4: rollout's episode 0, or edit's first episode with and without the edit."),
]
TrustOpt = Annotated[
    bool,
    typer.Option("--trust-policy-code", help="Let the policy file run its own code (SB3's loader, TorchScript): only for files you trust."),
]
PolicyOverride = Annotated[
    Optional[str], typer.Option("--policy", help="The rollout's policy file, if it has moved (same weights).")
]


class Bar:
    """A rich progress bar whose total may be set once the work is known."""

    def __init__(self, progress: Progress, description: str, total: int | None, unit: str) -> None:
        self.progress, self.unit = progress, unit
        self.task = progress.add_task(description, total=total)

    def start(self, total: int, already: int = 0) -> None:
        self.progress.update(self.task, total=total, completed=already)
        if already:
            out.print(f"resuming: {already} of {total} {self.unit} already done")

    def __call__(self, n: int = 1) -> None:
        self.progress.advance(self.task, n)


@contextmanager
def bar(description: str, total: int | None = None, unit: str = "units"):
    columns = (
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn()
    )  # fmt: skip
    with Progress(*columns, console=err, transient=False, disable=not err.is_terminal) as p:
        yield Bar(p, description, total, unit)


def _tls(ca: Path | None, cert: Path | None, key: Path | None) -> dict[str, str] | None:
    given = {k: str(v) for k, v in (("ca_file", ca), ("cert", cert), ("key", key)) if v is not None}
    return given or None


def _trust(flag: bool) -> None:
    """``--trust-policy-code`` for the rest of this command (one command per process; else the environment
    variable XNEURON_TRUST_POLICY_CODE decides)."""
    if flag:
        from xneuron_cli.policies.loaders import _TRUST

        _TRUST.set(True)


def _status(step: str, status: str, store: Path) -> None:
    if status == "cached":
        out.print(f"{step}: cache hit, {store} already holds it with this config (use --force to recompute)")
    elif status == "resumed":
        out.print(f"{step}: resumed and completed in {store}")
    else:
        out.print(f"{step}: done, written to {store}")


def _store(path: Path, create: bool = False):
    from xneuron_cli.store import Store

    return Store(path, create=create)


def _notes(store) -> None:
    for note in store.notes:
        out.print(f"note: {note}")


def _print_json(value) -> None:
    sys.stdout.write(json.dumps(value, indent=2) + "\n")


@app.command()
def rollout(
    env: Annotated[str, typer.Option(help="metadrive-like or gym:<ID>, e.g. gym:Walker2d-v5.")],
    store: StoreOpt = DEFAULT_STORE,
    policy: Annotated[
        Optional[str], typer.Option(help="Bundled name, SB3 .zip, TorchScript .pt or RLlib actor .npz (default: the env's bundled policy).")
    ] = None,
    episodes: Annotated[int, typer.Option(help="S: episodes to record.")] = 4,
    steps: Annotated[int, typer.Option(help="T: steps per episode.")] = 200,
    seed: Annotated[int, typer.Option(help="Seed of the episodes.")] = 0,
    env_kwargs: Annotated[Optional[str], typer.Option(help="JSON kwargs for the env, e.g. '{\"density\": 1}'.")] = None,
    force: ForceOpt = False,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
    video: VideoOpt = None,
    trust_policy_code: TrustOpt = False,
    activation: Annotated[Optional[str], typer.Option(help="The hidden activation of an SB3 zip that does not say it (e.g. Tanh).")] = None,
    tls_ca_file: TlsCaOpt = None,
    tls_cert: TlsCertOpt = None,
    tls_key: TlsKeyOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Record neuron activations and kinematic attributes over S episodes of T steps."""
    _trust(trust_policy_code)
    from xneuron_cli.config import parse_env_kwargs
    from xneuron_cli.parallel import default_workers
    from xneuron_cli.policies import default_policy
    from xneuron_cli.rollout import rollout as run

    kwargs = parse_env_kwargs(env_kwargs)
    policy = policy or default_policy(env)
    st = _store(store, create=True)
    with bar("rollout (episodes)", episodes, unit="episodes") as progress:
        status = run(
            st, env, policy, episodes, steps, seed, kwargs, force, progress,
            workers or default_workers(env), scheduler, on_start=progress.start, activation=activation,
            tls=_tls(tls_ca_file, tls_cert, tls_key),
        )  # fmt: skip
    group = st.group("rollout")
    lengths = group["length"][:]
    wrote = None
    if video is not None:
        from xneuron_cli.video import rollout_video

        wrote = str(rollout_video(st, video))
    if as_json:
        _print_json({"status": status, "store": str(store), "env": env, "policy": group.attrs["policy"], "episodes": len(lengths),
                     "lengths": lengths.tolist(), "neurons": len(group.attrs["neuron_names"]),
                     "attributes": group.attrs["attribute_names"], "notes": st.notes, "video": wrote})  # fmt: skip
        return
    _notes(st)
    _status("rollout", status, store)
    out.print(
        f"{env}: {len(lengths)} episodes, {int(lengths.min())}-{int(lengths.max())} steps, "
        f"{len(group.attrs['neuron_names'])} neurons, {len(group.attrs['attribute_names'])} attributes"
    )
    if wrote:
        out.print(f"wrote {wrote} (episode 0)", highlight=False)


@app.command()
def intervene(
    store: StoreOpt = DEFAULT_STORE,
    window: Annotated[int, typer.Option(help="w: steps after t0 summed into the effect.")] = 1,
    repeats: Annotated[int, typer.Option(help="R: moments t0 per episode.")] = 4,
    magnitude: Annotated[Optional[float], typer.Option(help="Intervention i (default: 10 x mean |activation|).")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the moments t0.")] = 0,
    normalize: Annotated[
        Normalize, typer.Option(help="Attribute units for Eq. 1: none (raw) or std (each attribute's rollout std).")
    ] = Normalize.none,
    force: ForceOpt = False,
    policy: PolicyOverride = None,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
    trust_policy_code: TrustOpt = False,
    tls_ca_file: TlsCaOpt = None,
    tls_cert: TlsCertOpt = None,
    tls_key: TlsKeyOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Perturb each neuron for one step at random moments and record how the attributes deviate."""
    _trust(trust_policy_code)
    from xneuron_cli.intervene import intervene as run
    from xneuron_cli.parallel import default_workers

    st = _store(store)
    with bar("intervene (episode-moments)", unit="episode-moments") as progress:
        status = run(
            st, magnitude, window, repeats, seed, force, policy, progress, progress.start,
            workers or default_workers(st.group("rollout").attrs["config"]["env"]), scheduler, normalize.value,
            tls=_tls(tls_ca_file, tls_cert, tls_key),
        )  # fmt: skip
    group = st.group("intervene")
    if as_json:
        _print_json({"status": status, "store": str(store), "magnitude": group.attrs["magnitude"], "window": window, "repeats": repeats,
                     "episodes_used": group.attrs["episodes_used"], "notes": st.notes})  # fmt: skip
        return
    _notes(st)
    _status("intervene", status, store)
    out.print(f"intervention i = {group.attrs['magnitude']:.4g}, window w = {window}, repeats R = {repeats}")


@app.command()
def interpret(
    store: StoreOpt = DEFAULT_STORE,
    top: Annotated[int, typer.Option(help="Rows to show.")] = 10,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    plot: PlotDirOpt = None,
) -> None:
    """Compute each neuron's Impact Factor, Preference Vector and Preference Factor."""
    from xneuron_cli.interpret import interpret as run
    from xneuron_cli.interpret import table

    st = _store(store)
    status = run(st, force)
    rows = table(st)
    if plot is not None:
        from xneuron_cli.plots import interpret_plots

        paths = interpret_plots(st, plot, top)
        err.print(f"wrote {len(paths)} PNGs to {plot}", highlight=False)
    if as_json:
        _print_json({"neurons": rows})
        return
    _status("interpret", status, store)
    t = Table(title=f"top {min(top, len(rows))} of {len(rows)} neurons by Impact Factor")
    for col in ("neuron", "I_n", "P_n", "preferred attribute", "share"):
        t.add_column(col, justify="right" if col != "preferred attribute" else "left")
    for r in rows[:top]:
        t.add_row(r["neuron"], f"{r['impact']:.4g}", f"{r['preference_factor']:.3f}", r["preferred"], f"{r['preferred_share']:+.2f}")
    out.print(t)


@app.command()
def locate(
    target: Annotated[Path, typer.Option(help="Target YAML (name, optional env, delta per attribute), or a bundled target's name (turn_left).")],
    store: StoreOpt = DEFAULT_STORE,
    alpha: Annotated[Optional[float], typer.Option(help="Minimum Impact Factor (default: 0.02 x max I_n).")] = None,
    beta: Annotated[float, typer.Option(help="Minimum Preference Factor.")] = 0.1,
    top: Annotated[int, typer.Option(help="Candidates to show.")] = 10,
    signed: Annotated[bool, typer.Option("--signed", help="Also match the negated target (edited with a negative value).")] = False,
    neurons: Annotated[int, typer.Option("--neurons", help="Also find a set of up to K (<= 4) neurons edited together.")] = 1,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Find the X-neuron whose preference best matches the target's change of attributes."""
    from xneuron_cli.config import load_target
    from xneuron_cli.locate import locate as run

    goal = load_target(target)
    result, status = run(_store(store), goal, alpha, beta, top, force, signed, neurons)
    if as_json:
        _print_json({k: result[k] for k in ("target", "candidates", "set") if k in result})
        return
    _status(f"locate {goal.name}", status, store)
    t = Table(title=f"X-neuron candidates for {goal.name} ({result['n_candidates']} pass I_n > {result['alpha']:.4g}, P_n > {result['beta']})")
    for col in ("rank", "neuron", "distance", "I_n", "P_n"):
        t.add_column(col, justify="right")
    for k, c in enumerate(result["candidates"], 1):
        t.add_row(str(k), c["neuron"], f"{c['distance']:.4f}", f"{c['impact']:.4g}", f"{c['preference_factor']:.3f}")
    out.print(t)
    if "set" in result:
        members = ", ".join(f"{m['neuron']} x {m['coefficient']:.3g}" for m in result["set"]["neurons"])
        out.print(f"set edited together (coefficients c_n = e_n / i): {members}; "
                  f"relative residual {result['set']['relative_residual']:.3f}")  # fmt: skip


@app.command()
def edit(
    store: StoreOpt = DEFAULT_STORE,
    target: Annotated[Optional[Path], typer.Option(help="Target YAML or a bundled target's name; the X-neuron comes from `locate`.")] = None,
    neuron: Annotated[Optional[str], typer.Option(help="Edit this neuron (L:i) instead of the located one.")] = None,
    value: Annotated[Optional[float], typer.Option(help="Apply this edit value as is (no search).")] = None,
    start: Annotated[Optional[int], typer.Option(help="Step the edit starts at (default: T/4).")] = None,
    duration: Annotated[Optional[str], typer.Option(help="Steps the edit stays on (default: 10), or 'end': to the episodes' end.")] = None,
    episodes: Annotated[Optional[int], typer.Option(help="Tuning episodes (default: up to 8 of the rollout's).")] = None,
    max_iterations: Annotated[int, typer.Option(help="Search rounds per candidate (the batched grid is the first).")] = 8,
    tolerance: Annotated[float, typer.Option(help="Reached when the achieved share of the target is within this of 1.")] = 0.1,
    bound: Annotated[Optional[float], typer.Option(help="Largest |e| searched (default: 10 x max(i, q99 |h_n|)).", min=0)] = None,
    allow_flip: Annotated[bool, typer.Option("--allow-flip", help="Also search the sign opposite to the located one.")] = False,
    candidates: Annotated[int, typer.Option(help="Located candidates to try down the ranking until one reaches the target.", min=1)] = 3,
    heldout: Annotated[int, typer.Option(help="Fresh episodes (not used to tune) the value is judged on.", min=0)] = 4,
    estimator: Annotated[Estimator, typer.Option(help="Estimate put in the grid: paper (i|Δ|/I_n) or projected (i|Δ|²/<I_n,Δ>).")] = Estimator.paper,
    force: ForceOpt = False,
    policy: PolicyOverride = None,
    as_json: JsonOpt = False,
    plot: Annotated[Optional[Path], typer.Option("--plot", help="Write the attributes over time, edited vs not (PNG).")] = None,
    video: VideoOpt = None,
    trust_policy_code: TrustOpt = False,
) -> None:
    """Find the value added to the X-neuron so that the agent does the target: a bounded search, judged on held-out episodes."""
    _trust(trust_policy_code)
    from xneuron_cli.config import load_target
    from xneuron_cli.edit import edit as run

    goal = load_target(target) if target else None
    if duration not in (None, "end") and not duration.isdigit():
        raise XNeuronError(f"--duration {duration!r} is not a number of steps or 'end'")
    held = duration if duration in (None, "end") else int(duration)
    with bar("edit (search rounds)", max_iterations if value is None else 1) as progress:
        result, status = run(
            _store(store), goal, neuron, value, start, held, episodes, max_iterations, tolerance, force, policy, progress,
            bound, allow_flip, candidates, heldout, estimator.value,
        )  # fmt: skip
    _edit_outputs(_store(store), result, plot, video, policy)
    if as_json:
        keys = ("target", "status", "neuron", "index", "rank", "sign", "bound", "estimate", "estimates", "value", "iterations",
                "evaluations", "share", "target_change", "achieved_change", "steady_change", "heldout_share", "heldout_change",
                "heldout_steady_change", "heldout_ended", "heldout_episodes", "edits", "tried", "start", "duration")  # fmt: skip
        _print_json({k: result.get(k) for k in keys})
        return
    _status(f"edit {result['target'] or result['neuron']}", status, store)
    out.print(_edit_sentence(result), highlight=False, soft_wrap=True)
    t = Table(title="mean change of attributes while the edit is on (edited - unedited)")
    t.add_column("attribute")
    t.add_column("target", justify="right")
    t.add_column("tuning", justify="right")
    t.add_column("held-out", justify="right")
    for name, achieved in result["achieved_change"].items():
        wanted = result["target_change"][name] if result["target_change"] else None
        held_out = (result.get("heldout_change") or {}).get(name)
        t.add_row(name, "" if wanted is None else f"{wanted:+.4g}", f"{achieved:+.4g}", "" if held_out is None else f"{held_out:+.4g}")
    out.print(t)


def _edit_sentence(result: dict) -> str:
    """What the edit found, in plain words: reached or not, with which neuron, value and share, and held out."""
    window = f"steps {result['start']}-{result['start'] + result['duration'] - 1}"
    edit_text = f"neuron {result['neuron']} += {result['value']:.4g}" + (f" (|e| <= {result['bound']:.3g})" if result.get("bound") else "")
    if result["status"] == "applied":
        text = f"applied {edit_text} on {window} of {result['episodes']} episodes"
    else:
        shown = f"{result['share']:.0%}" if result.get("share") is not None else "-"
        if result["status"] == "reached":
            text = f"reached the target with {edit_text}: {shown} of the asked change on {window} of {result['episodes']} tuning episodes"
        else:
            text = f"could not reach the target: the best edit, {edit_text}, gives {shown} of the asked change on {window}"
        if result.get("iterations"):
            text += f", after {result['iterations']} search rounds ({result['evaluations']} values)"
        if result.get("rank", 1) > 1 or len(result.get("tried", [])) > 1:
            text += f"; candidate {result['rank']} of {len(result['tried'])} tried"
    if result.get("heldout_share") is not None:
        text += f". On {result['heldout_episodes']} held-out episodes: {result['heldout_share']:.0%}, {result['heldout_ended']} ended"
    return text + "."


def _edit_outputs(st, result: dict, plot: Path | None, video: Path | None, policy: str | None) -> None:
    """The edit's PNG and mp4, if asked for; messages go to stderr so ``--json`` stays parseable."""
    step = f"edit/{result['target'] or 'manual-' + result['neuron'].replace(':', '-')}"
    if plot is not None:
        from xneuron_cli.plots import edit_plot

        err.print(f"wrote {edit_plot(st, step, plot)}", highlight=False)
    if video is not None:
        from xneuron_cli.video import edit_video

        err.print(f"wrote {edit_video(st, step, video, policy)}", highlight=False)


@app.command()
def report(
    store: StoreOpt = DEFAULT_STORE,
    out_file: Annotated[Path, typer.Option("--out", help="The HTML file to write.")] = Path("report.html"),
    top: Annotated[int, typer.Option(help="Radar charts of this many neurons by Impact Factor.")] = 8,
) -> None:
    """Write one self-contained HTML report: summary, sortable neuron table, radar charts, locate and edit results."""
    from xneuron_cli.report import write_report

    path = write_report(_store(store), out_file, top)
    out.print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB); open it in a browser, it needs no network", highlight=False)


@app.command()
def dissect(
    store: StoreOpt = DEFAULT_STORE,
    window: Annotated[int, typer.Option(help="STFT window (steps).", min=4)] = 32,
    faithful: Annotated[bool, typer.Option("--faithful", help="As metadriverse/policydissect computes it (docs/method.md).")] = False,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """The Policy Dissection baseline: match each attribute to the neuron with the nearest spectrum."""
    from xneuron_cli.dissect import dissect as run

    result, status = run(_store(store), window, force, faithful)
    if as_json:
        _print_json(result)
        return
    _status("dissect", status, store)
    kind = "faithful to the original, " if result["faithful"] else ""
    t = Table(title=f"Policy Dissection: nearest neuron per attribute ({kind}STFT window {result['window']})")
    for col in ("attribute", "trace", "neuron", "distance", "sign"):
        t.add_column(col, justify="left" if col in ("attribute", "trace") else "right")
    for r in result["matches"]:
        t.add_row(r["attribute"], r["trace"], r["neuron"], f"{r['distance']:.4f}", f"{r['sign']:+d}")
    out.print(t)


@app.command()
def evaluate(
    suites: Annotated[list[Path], typer.Argument(help="Suite files, e.g. examples/evaluate/metadrive-like.yaml.")],
    out_dir: Annotated[Path, typer.Option("--out-dir", help="Directory: one subdirectory per suite (stores, results, plots).")],
    markdown: Annotated[
        Optional[Path], typer.Option("--markdown", help="Also write every suite's tables into FILE (plots into img/results beside it).")
    ] = None,
    preamble: Annotated[Optional[Path], typer.Option(help="Text put at the top of --markdown's file.")] = None,
    smoke: Annotated[bool, typer.Option("--smoke", help="Reduced sizes, to check quickly that every table fills.")] = False,
    check: Annotated[bool, typer.Option("--check", help="Exit non-zero unless every table cell of every suite is filled.")] = False,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    trust_policy_code: TrustOpt = False,
) -> None:
    """The paper's comparisons: locating success and fine-tuning cost of Policy Dissection and X-neuron."""
    _trust(trust_policy_code)
    from xneuron_cli.evaluate import evaluate as run
    from xneuron_cli.evaluate import check_filled, load_suite, write_markdown

    if preamble is not None and not preamble.is_file():
        raise XNeuronError(f"--preamble {preamble} does not exist; pass a Markdown file or leave it out")
    names = [load_suite(s)[0].name for s in suites]  # every suite is checked before any runs
    summaries = []
    with bar("evaluate", unit="steps") as progress:
        for suite, name in zip(suites, names):
            summaries.append(run(suite, out_dir / (name + ("-smoke" if smoke else "")), force, progress, smoke))
    if check:
        for summary in summaries:
            check_filled(summary)
    if markdown:
        write_markdown(summaries, markdown, preamble)
    if as_json:
        _print_json(summaries)
        return
    for result in summaries:
        _locating_table(result)
        out.print(f"results: {Path(result['out']) / 'results.md'} (tables and plots), store {Path(result['out']) / 'results'}")
    if markdown:
        out.print(f"markdown: {markdown}")


def _locating_table(result: dict) -> None:
    table = result["locating"]
    behaviours = list(next(iter(table.values())))
    t = Table(title=f"{result['suite']}: locating success rate on held-out episodes, mean [95% interval]")
    t.add_column("method")
    for b in behaviours:
        t.add_column(b, justify="right")
    t.add_column("mean iterations", justify="right")
    for method, row in table.items():
        iterations = sum(row[b]["mean_iterations"] for b in behaviours) / len(behaviours)
        cells = [f"{row[b]['success_rate']:.2f} [{row[b]['interval']['low']:.2f}, {row[b]['interval']['high']:.2f}]" for b in behaviours]
        t.add_row(method, *cells, f"{iterations:.2f}")
    out.print(t)


@app.command()
def envs(
    names: Annotated[Optional[list[str]], typer.Argument(help="Envs to describe (default: the known ones).")] = None,
    as_json: JsonOpt = False,
) -> None:
    """List environments and their kinematic attributes (with units)."""
    from xneuron_cli.envs import KNOWN, make_env

    rows = []
    for spec in names or list(KNOWN):
        env = make_env(spec, KNOWN.get(spec, {}).get("kwargs", {}))
        rows.append({"env": spec, "kwargs": KNOWN.get(spec, {}).get("kwargs", {}), **env.describe()})
        env.close()
    if as_json:
        _print_json(rows)
        return
    for r in rows:
        kw = f" --env-kwargs '{json.dumps(r['kwargs'])}'" if r["kwargs"] else ""
        attrs = ", ".join(f"{a['name']} ({a['unit']})" if a["unit"] else a["name"] for a in r["attributes"])
        out.print(f"[bold]{escape(r['env'])}[/bold]{escape(kw)}: obs {r['observation_size']}, act {r['action_size']}")
        out.print(f"  attributes: {escape(attrs)}", highlight=False)


@app.command()
def policies(
    path: Annotated[Optional[str], typer.Argument(help="A policy file or bundled name to inspect.")] = None,
    env: Annotated[Optional[str], typer.Option(help="The env the file drives (needed for its action bounds).")] = None,
    env_kwargs: Annotated[Optional[str], typer.Option(help="JSON kwargs for the env.")] = None,
    as_json: JsonOpt = False,
    trust_policy_code: TrustOpt = False,
    activation: Annotated[Optional[str], typer.Option(help="The hidden activation of an SB3 zip that does not say it (e.g. Tanh).")] = None,
) -> None:
    """List the bundled policies, or inspect one file: its format, layers and neuron count."""
    _trust(trust_policy_code)
    from xneuron_cli.config import parse_env_kwargs
    from xneuron_cli.policies import BUNDLED, bundled_info
    from xneuron_cli.session import open_pair

    if path is None:
        rows = bundled_info()
        for r in rows:
            if r["present"]:
                e, p = open_pair(r["env"], {}, r["name"])
                r.update(neurons=p.n_neurons, layer_sizes=p.layer_sizes)
                e.close()
    else:
        spec = env or (BUNDLED[path][1] if path in BUNDLED else None)
        if spec is None:
            raise XNeuronError("pass --env with the env this policy drives, e.g. --env gym:Walker2d-v5")
        e, p = open_pair(spec, parse_env_kwargs(env_kwargs), path, activation)
        rows = [{"name": path, "env": spec, **p.describe(), "neurons": p.n_neurons}]
        e.close()
    if as_json:
        _print_json(rows)
        return
    for r in rows:
        layers = " + ".join(map(str, r.get("layer_sizes", []))) or "?"
        out.print(f"[bold]{r['name']}[/bold] (env {r['env']}): {r.get('neurons', '?')} neurons ({layers})")
        if r.get("description"):
            out.print(f"  {r['description']}")
        e = r.get("evaluation") or {}
        if "mean_return" in e:  # the locomotion zoo's measurement (docs/policies.md), from the .json beside the file
            seeds = len(e.get("seeds", []))
            out.print(f"  measured: {e['mean_return']:.0f} ± {e['std_return']:.0f} return over {seeds} seeds, "
                      f"{e['mean_distance_x']:.0f} m forward, {e['falls']}/{seeds} falls")  # fmt: skip


@app.command()
def train(
    env: Annotated[str, typer.Option(help="gymnasium MuJoCo env with a Box action, e.g. gym:HalfCheetah-v5.")],
    algo: Annotated[Algo, typer.Option(help="ppo or sac (stable-baselines3).")],
    steps: Annotated[int, typer.Option(help="Environment steps to train for.")],
    out_file: Annotated[Path, typer.Option("--out", help="Where to write the best policy (.zip, loads with --policy FILE).")],
    seed: Annotated[int, typer.Option(help="Seed: the same seed and settings give the same weights.")] = 0,
    env_kwargs: Annotated[Optional[str], typer.Option(help="JSON kwargs for the env.")] = None,
    eval_every: Annotated[int, typer.Option(help="Evaluate (deterministic action, fixed seeds) every N steps.")] = 10_000,
    eval_episodes: Annotated[int, typer.Option(help="Episodes per periodic evaluation (seeds 1000, 1001, ...).")] = 5,
    checkpoints: Annotated[Optional[Path], typer.Option(help="Full last model + replay buffer (default <out>.checkpoints).")] = None,
    resume: Annotated[Optional[Path], typer.Option(help="Continue from the checkpoints dir of an earlier run.")] = None,
    checkpoint_every: Annotated[int, typer.Option(help="Save the full checkpoint every N steps (0: only at the end).")] = 50_000,
    as_json: JsonOpt = False,
) -> None:
    """Train a locomotion policy (2x256 tanh MLP) with stable-baselines3; keep the best one by evaluation return."""
    from xneuron_cli.config import parse_env_kwargs
    from xneuron_cli.training.locomotion import train as run

    def line(row: dict) -> None:
        mark = "  new best, saved" if row["best"] else ""
        out.print(
            f"eval @ {row['steps']:>8} steps ({row['wall_seconds']:.0f} s): return {row['mean_return']:.1f} ± {row['std_return']:.1f}, "
            f"distance x {row['mean_distance_x']:.1f} m, forward {row['mean_forward_speed']:.2f} m/s, falls {row['falls']}/{len(row['seeds'])}{mark}",
            highlight=False,
            soft_wrap=True,
        )

    command = "xneuron train " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else ""
    with bar(f"train {algo.value} on {env} (steps)", steps) as progress:
        report = run(env, algo.value, steps, out_file, seed, parse_env_kwargs(env_kwargs), eval_every, eval_episodes,
                     checkpoints, resume, on_step=progress, on_eval=line, command=command,
                     checkpoint_every=checkpoint_every)  # fmt: skip
    best = report["best"]
    if as_json:
        _print_json(report)
        return
    out.print(
        f"train: done, best policy (return {best['mean_return']:.1f} at {best['steps']} steps) written to "
        f"{out_file.with_suffix('.zip')}; {report['steps_per_second']:.0f} steps/s; full checkpoint in {report['checkpoints']}"
    )


def _split(values: list[str] | None) -> list[str]:
    """Values given as repeated flags, trailing words or comma lists, in order."""
    return [v for value in values or [] for v in value.split(",") if v]


@app.command()
def commands(
    out_file: Annotated[Path, typer.Option("--out", help="The commands YAML to write.")],
    store: StoreOpt = DEFAULT_STORE,
    from_edits: Annotated[
        Optional[list[str]], typer.Option("--from-edits", help="Edits of the store to make commands of (edit/<NAME>).")
    ] = None,
    names: Annotated[Optional[list[str]], typer.Argument(help="More edit names, e.g. --from-edits turn_left turn_right.")] = None,
    keys: Annotated[
        Optional[list[str]], typer.Option("--keys", help="NAME=KEY (pygame key names), e.g. --keys jump=j,flip=f.")
    ] = None,
    as_json: JsonOpt = False,
) -> None:
    """Write a commands file for `xneuron play` from the located and fine-tuned edits in a store."""
    from xneuron_cli.control import commands_from_store, save_commands

    pairs = {}
    for item in _split(keys):
        name, sep, key = item.partition("=")
        if not sep or not name or not key:
            raise XNeuronError(f"--keys {item!r} is not NAME=KEY, e.g. --keys turn_left=a")
        pairs[name] = key
    made = commands_from_store(_store(store), _split(from_edits) + _split(names), pairs)
    save_commands(made, out_file)
    if as_json:
        _print_json({"out": str(out_file), **made.model_dump(exclude_none=True)})
        return
    out.print(f"commands: wrote {len(made.commands)} to {out_file}")
    for name, c in made.commands.items():
        edits = ", ".join(f"{e.neuron} {'+=' if e.mode == 'add' else '='} {e.value:.4g}" for e in c.edits)
        out.print(escape(f"  [{c.key}] {name}: {edits}, hold {c.hold} steps"), highlight=False)


@app.command()
def play(
    policy: Annotated[str, typer.Option(help="The policy the commands were made for (bundled name or file).")],
    commands_file: Annotated[Path, typer.Option("--commands", help="Commands YAML (`xneuron commands` writes one).")],
    env: Annotated[Optional[str], typer.Option(help="metadrive-like or gym:<ID> (default: the commands file's env).")] = None,
    env_kwargs: Annotated[Optional[str], typer.Option(help="JSON kwargs for the env.")] = None,
    seed: Annotated[int, typer.Option(help="Seed: episode e is reset like rollout's episode e.", min=0)] = 0,
    steps: Annotated[int, typer.Option(help="T: steps per episode (then the next one starts).", min=1)] = 800,
    script: Annotated[Optional[Path], typer.Option(help="Play this timed command list, no window (docs/play.md).")] = None,
    record: Annotated[Optional[Path], typer.Option(help="Run record JSON (default: beside the commands' store).")] = None,
    fps: Annotated[Optional[float], typer.Option(help="Window steps per second (default: real time; 0: as fast as possible).", min=0)] = None,
    video: Annotated[Optional[Path], typer.Option("--video", help="With --script: also write the play as FILE.mp4.")] = None,
    trust_policy_code: TrustOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Drive the policy with commands: keys in a live window, or a timed --script headless."""
    _trust(trust_policy_code)
    from xneuron_cli.config import parse_env_kwargs
    from xneuron_cli.control import load_commands
    from xneuron_cli.play import Setup, play_live, play_script

    spec = env or load_commands(commands_file).env
    if spec is None:
        raise XNeuronError(f"{commands_file} names no env; pass --env, e.g. --env metadrive-like")
    if video is not None and script is None:
        raise XNeuronError("--video needs --script (a live play is already on screen)")
    setup = Setup(spec, parse_env_kwargs(env_kwargs), policy, commands_file, seed, steps, script)
    rec, rec_path, traces_path = play_script(setup, record) if script else play_live(setup, fps, record)
    if video is not None:
        from xneuron_cli.video import play_video

        out.print(f"wrote {play_video(rec, traces_path, video)}", highlight=False)
    played = sum(e["steps"] for e in rec["episodes"])
    if as_json:
        _print_json({"record": str(rec_path), "traces": str(traces_path), "steps": played, **rec})
        return
    out.print(
        f"play: {played} steps in {len(rec['episodes'])} episode(s), {rec['human_involvement']} commands given; "
        f"record {rec_path}, traces {traces_path}"
    )


def _show_warning(message, category, filename, lineno, file=None, line=None, _default=warnings.showwarning) -> None:
    """xneuron's own warnings (e.g. the slower lockstep path) as one ``note:`` line; others as Python shows them."""
    if "xneuron_cli" in str(filename):
        err.print(f"note: {message}", markup=False, highlight=False, soft_wrap=True)
    else:
        _default(message, category, filename, lineno, file, line)


def _damage_message() -> str:
    """A chunk failed its checksum while a command read it: which step holds it, and how to recompute it."""
    from xneuron_cli.store import Store

    argv = sys.argv[1:]
    path = argv[argv.index("--store") + 1] if "--store" in argv[:-1] else None
    found = []
    if path:
        try:
            found = Store(path, create=False).find_damage()
        except (XNeuronError, OSError, ValueError):
            found = []
    if not found:
        return "a chunk of a store failed its checksum (a damaged file); rerun the step that wrote it to recompute it"
    step, array = found[0]
    return (
        f"{step} in {path} is damaged (a chunk of {array} fails its checksum); rerun `xneuron {step.split('/')[0]} --store {path} ...` "
        "with its options to recompute the damaged part (the rest is kept)"
    )


def main() -> None:
    """Console entry point: one-line errors, no tracebacks, non-zero exit.

    The command (not the library) sets what a headless machine needs where it is unset: MuJoCo renders with
    OSMesa off-screen (``apt-get install libosmesa6``; MUJOCO_GL=egl or glfw to use another), pygame with
    SDL's dummy driver when there is no display."""
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # no pygame banner on stdout (--json stays parseable)
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    warnings.showwarning = _show_warning
    try:
        app()
    except SystemExit as exc:
        if exc.code == 130:  # typer's exit on Ctrl-C, which it leaves silent
            err.print("interrupted; what was written is kept, rerun the same command to resume", soft_wrap=True)
        raise
    except XNeuronError as exc:
        err.print(f"error: {exc}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(1)
    except (ValueError, RuntimeError) as exc:
        from xneuron_cli.store import is_damage

        if not is_damage(exc):
            raise
        err.print(f"error: {_damage_message()}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(1)
    except OSError as exc:
        from xneuron_cli.store import disk_full

        if not disk_full(exc):
            raise
        err.print(
            "error: no space left on the device holding the store; free space or use another --store, "
            "then rerun the same command to resume (what was written is kept)",
            markup=False, highlight=False, soft_wrap=True,
        )  # fmt: skip
        sys.exit(1)


if __name__ == "__main__":
    main()
