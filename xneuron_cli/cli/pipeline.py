"""The pipeline's commands: ``rollout``, ``intervene``, ``interpret``, ``locate``, ``edit`` (the method in order), and
``report`` and ``dissect`` on the same store. Each builds its step's config from the flags (the defaults are the
config model's), calls the step and prints."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from xneuron_cli.cli import tables
from xneuron_cli.cli.app import (
    DEFAULT_STORE, Estimator, ForceOpt, JsonOpt, Normalize, PlotDirOpt, PolicyOverride, ScaleOut, StoreOpt, TrustOpt, Units, VideoOpt, DirectionKind,
    app, bar, err, notes, open_store, option, out, print_json, scale_out_options, status, trust,
)  # fmt: skip
from xneuron_cli.config import DirectionsConfig, DissectConfig, EditConfig, FeaturesConfig, InterpretView, InterveneConfig, LocateConfig, ReportView, RolloutConfig, default
from xneuron_cli.errors import XNeuronError


@app.command()
@scale_out_options
def rollout(
    env: Annotated[str, option(RolloutConfig, "env")],
    store: StoreOpt = DEFAULT_STORE,
    policy: Annotated[
        Optional[str], typer.Option(help="Bundled name, SB3 .zip (a vecnormalize.pkl beside it is applied), an rl-zoo3 model folder, "
                                         "TorchScript .pt or RLlib actor .npz (default: the env's bundled policy).")
    ] = None,
    vecnormalize: Annotated[
        Optional[Path], typer.Option(help="VecNormalize statistics (vecnormalize.pkl) saved with the model, where not beside it.")
    ] = None,
    episodes: Annotated[int, option(RolloutConfig, "episodes")] = default(RolloutConfig, "episodes"),
    steps: Annotated[int, option(RolloutConfig, "steps")] = default(RolloutConfig, "steps"),
    seed: Annotated[int, option(RolloutConfig, "seed")] = default(RolloutConfig, "seed"),
    env_kwargs: Annotated[Optional[str], option(RolloutConfig, "env_kwargs")] = None,
    force: ForceOpt = False,
    scale_out: ScaleOut = ScaleOut(),
    video: VideoOpt = None,
    trust_policy_code: TrustOpt = False,
    activation: Annotated[Optional[str], typer.Option(help="The hidden activation of an SB3 zip that does not say it (e.g. Tanh).")] = None,
    as_json: JsonOpt = False,
) -> None:
    """Record neuron activations and kinematic attributes over S episodes of T steps."""
    trust(trust_policy_code)
    from xneuron_cli.config import parse_env_kwargs, validated
    from xneuron_cli.method.rollout import rollout as run
    from xneuron_cli.policies import default_policy
    from xneuron_cli.store.records import ROLLOUT

    config = validated(RolloutConfig, env=env, env_kwargs=parse_env_kwargs(env_kwargs), episodes=episodes, steps=steps, seed=seed)
    policy = policy or default_policy(env)
    st = open_store(store, create=True)
    with bar("rollout (episodes)", episodes, unit="episodes") as progress:
        runtime = scale_out.runtime(env, force=force, progress=progress, on_start=progress.start)
        info = run(st, config, policy, runtime, activation, str(vecnormalize) if vecnormalize else None)
    lengths = st.group(ROLLOUT)["length"][:]
    wrote = None
    if video is not None:
        from xneuron_cli.outputs.video import rollout_video

        wrote = str(rollout_video(st, video))
    if as_json:
        # the record as the store keeps it (store/records.py: RolloutInfo), and what this run did
        print_json({"status": info.ran, "store": str(store), **info.to_json(), "lengths": lengths.tolist(), "notes": st.notes, "video": wrote})
        return
    notes(st)
    status("rollout", info.ran, store)
    out.print(
        f"{env}: {len(lengths)} episodes, {int(lengths.min())}-{int(lengths.max())} steps, "
        f"{len(info.neuron_names)} neurons, {len(info.attribute_names)} attributes"
    )
    if info.policy_info.get("normalizer"):
        out.print(f"observations normalised as in training, by {info.policy_info['normalizer']['file']}", highlight=False, soft_wrap=True)
    if wrote:
        out.print(f"wrote {wrote} (episode 0)", highlight=False)


@app.command()
def features(
    store: StoreOpt = DEFAULT_STORE,
    layers: Annotated[Optional[list[int]], option(FeaturesConfig, "layers", "--layers")] = default(FeaturesConfig, "layers"),
    expansion: Annotated[int, option(FeaturesConfig, "expansion")] = default(FeaturesConfig, "expansion"),
    k: Annotated[int, option(FeaturesConfig, "k", "--k")] = default(FeaturesConfig, "k"),
    epochs: Annotated[int, option(FeaturesConfig, "epochs")] = default(FeaturesConfig, "epochs"),
    batch: Annotated[int, option(FeaturesConfig, "batch")] = default(FeaturesConfig, "batch"),
    lr: Annotated[float, option(FeaturesConfig, "lr")] = default(FeaturesConfig, "lr"),
    seed: Annotated[int, option(FeaturesConfig, "seed")] = default(FeaturesConfig, "seed"),
    force: ForceOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Train a sparse autoencoder on each layer's recorded activations: its features are units to intervene on."""
    from xneuron_cli.config import validated
    from xneuron_cli.method.features import features as run
    from xneuron_cli.sim.units import Runtime

    config = validated(FeaturesConfig, layers=layers or None, expansion=expansion, k=k, epochs=epochs, batch=batch, lr=lr, seed=seed)
    st = open_store(store)
    info = run(st, config, Runtime(force=force))
    if as_json:
        print_json({"status": info.ran, "store": str(store), **info.to_json(), "notes": st.notes})  # the record: FeaturesInfo
        return
    notes(st)
    status("features", info.ran, store)
    for layer, q in info.layers.items():
        out.print(f"layer {layer}: {q['features']} features, explained variance {q['explained_variance']:.3f}, mean L0 "
                  f"{q['mean_l0']:.1f}, {q['dead']} dead", highlight=False)  # fmt: skip
    out.print(f"{len(info.unit_names)} live features are units: `intervene --units features` works on them", highlight=False)


@app.command()
def directions(
    kind: Annotated[DirectionKind, option(DirectionsConfig, "kind")],
    store: StoreOpt = DEFAULT_STORE,
    target: Annotated[Optional[list[str]], typer.Option(
        "--target", metavar="TARGET", help="Steering: a target (file or bundled name; repeat for more).")] = None,
    layers: Annotated[Optional[list[int]], option(DirectionsConfig, "layers", "--layers")] = default(DirectionsConfig, "layers"),
    share: Annotated[float, option(DirectionsConfig, "share")] = default(DirectionsConfig, "share"),
    count: Annotated[int, option(DirectionsConfig, "count")] = default(DirectionsConfig, "count"),
    norm: Annotated[float, option(DirectionsConfig, "norm")] = default(DirectionsConfig, "norm"),
    seed: Annotated[int, option(DirectionsConfig, "seed")] = default(DirectionsConfig, "seed"),
    force: ForceOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Make steering vectors (one per target and layer) or random directions: units to intervene on."""
    from xneuron_cli.config import validated
    from xneuron_cli.method.directions import directions as run
    from xneuron_cli.sim.units import Runtime

    config = validated(DirectionsConfig, kind=kind.value, targets=target or [], layers=layers or None, share=share, count=count,
                       norm=norm, seed=seed)  # fmt: skip
    st = open_store(store)
    info = run(st, config, Runtime(force=force))
    if as_json:
        print_json({"status": info.ran, "store": str(store), **info.to_json(), "notes": st.notes})  # the record: DirectionsInfo
        return
    notes(st)
    status("directions", info.ran, store)
    out.print(f"{len(info.unit_names)} {kind.value} directions, norms {min(info.norms):.3g}-{max(info.norms):.3g}: "
              "`intervene --units directions` works on them", highlight=False)  # fmt: skip


@app.command()
@scale_out_options
def intervene(
    store: StoreOpt = DEFAULT_STORE,
    window: Annotated[int, option(InterveneConfig, "window")] = default(InterveneConfig, "window"),
    repeats: Annotated[int, option(InterveneConfig, "repeats")] = default(InterveneConfig, "repeats"),
    magnitude: Annotated[Optional[float], option(InterveneConfig, "magnitude")] = default(InterveneConfig, "magnitude"),
    seed: Annotated[int, option(InterveneConfig, "seed")] = default(InterveneConfig, "seed"),
    normalize: Annotated[Normalize, option(InterveneConfig, "normalize")] = Normalize(default(InterveneConfig, "normalize")),
    screen: Annotated[Optional[int], option(InterveneConfig, "screen", metavar="K")] = default(InterveneConfig, "screen"),
    screen_per_direction: Annotated[int, option(InterveneConfig, "screen_per_direction")] = default(InterveneConfig, "screen_per_direction"),
    screen_check: Annotated[int, option(InterveneConfig, "screen_check")] = default(InterveneConfig, "screen_check"),
    screen_target: Annotated[Optional[list[str]], typer.Option(
        "--screen-target", metavar="TARGET", help="With a screen: a target to be located later (file or bundled name; "
        "repeat for more), whose first --screen-per-target candidates by the screen are branched too.")] = None,
    screen_per_target: Annotated[int, option(InterveneConfig, "screen_per_target")] = default(InterveneConfig, "screen_per_target"),
    units: Annotated[Units, option(InterveneConfig, "units")] = Units(default(InterveneConfig, "units")),
    force: ForceOpt = False,
    policy: PolicyOverride = None,
    scale_out: ScaleOut = ScaleOut(),
    trust_policy_code: TrustOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Perturb each neuron for one step at random moments and record how the attributes deviate."""
    trust(trust_policy_code)
    from xneuron_cli.config import validated
    from xneuron_cli.method.intervene import intervene as run
    from xneuron_cli.store.records import RolloutInfo

    config = validated(InterveneConfig, magnitude=magnitude, window=window, repeats=repeats, seed=seed, normalize=normalize.value,
                       screen=screen, screen_per_direction=screen_per_direction, screen_check=screen_check,
                       screen_targets=screen_target or [], screen_per_target=screen_per_target, units=units.value)  # fmt: skip
    st = open_store(store)
    with bar("intervene (episode-moments)", unit="episode-moments") as progress:
        runtime = scale_out.runtime(RolloutInfo.read(st).env, force=force, policy=policy, progress=progress, on_start=progress.start)
        info = run(st, config, runtime)
    if as_json:
        print_json({"status": info.ran, "store": str(store), **info.to_json(), "notes": st.notes})  # the stored record: InterveneInfo
        return
    notes(st)
    status("intervene", info.ran, store)
    out.print(f"intervention i = {info.magnitude:.4g}, window w = {window}, repeats R = {repeats}")
    if info.screen_quality:
        q = info.screen_quality
        targets = f", and the first {screen_per_target} for each of {len(config.screen_targets)} targets" if config.screen_targets else ""
        out.print(f"screen: branched {q['kept']} (its top {screen} by I_n and the first {screen_per_direction} for each attribute and sign{targets}) and {q['checked']} others at random of {len(RolloutInfo.read(st).neuron_names)} "
                  f"neurons; rank correlation with the exact I_n {q['spearman']:.2f}; {q['missed']} of the {q['checked']} "
                  f"checked are in the exact top {q['top']} (top-{q['top']} recall about {q['top_recall']:.2f})", highlight=False, soft_wrap=True)  # fmt: skip


@app.command()
def interpret(
    store: StoreOpt = DEFAULT_STORE,
    top: Annotated[int, option(InterpretView, "top")] = default(InterpretView, "top"),
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    plot: PlotDirOpt = None,
) -> None:
    """Compute each neuron's Impact Factor, Preference Vector and Preference Factor."""
    from xneuron_cli.method.interpret import interpret as run
    from xneuron_cli.method.interpret import table
    from xneuron_cli.sim.units import Runtime

    st = open_store(store)
    done = run(st, Runtime(force=force)).ran
    notes(st)
    rows = table(st)
    if plot is not None:
        from xneuron_cli.outputs.plots import interpret_plots

        paths = interpret_plots(st, plot, top)
        err.print(f"wrote {len(paths)} PNGs to {plot}", highlight=False)
    if as_json:
        print_json({"neurons": rows})
        return
    status("interpret", done, store)
    out.print(tables.interpret_table(rows, top))


@app.command()
def locate(
    target: Annotated[Path, typer.Option(help="Target YAML (name, optional env, delta per attribute), or a bundled target's name (turn_left).")],
    store: StoreOpt = DEFAULT_STORE,
    alpha: Annotated[Optional[float], option(LocateConfig, "alpha")] = default(LocateConfig, "alpha"),
    beta: Annotated[float, option(LocateConfig, "beta")] = default(LocateConfig, "beta"),
    top: Annotated[int, option(LocateConfig, "top")] = default(LocateConfig, "top"),
    signed: Annotated[bool, option(LocateConfig, "signed", "--signed")] = default(LocateConfig, "signed"),
    neurons: Annotated[int, option(LocateConfig, "neurons")] = default(LocateConfig, "neurons"),
    twins: Annotated[bool, option(LocateConfig, "twins", "--twins")] = default(LocateConfig, "twins"),
    force: ForceOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Find the X-neuron whose preference best matches the target's change of attributes."""
    from xneuron_cli.config import load_target, validated
    from xneuron_cli.method.locate import locate as run
    from xneuron_cli.sim.units import Runtime

    goal = load_target(target)
    config = validated(LocateConfig, alpha=alpha, beta=beta, top=top, signed=signed, neurons=neurons, twins=twins)
    st = open_store(store)
    result = run(st, goal, config, Runtime(force=force))
    if as_json:
        print_json({k: v for k, v in result.to_json().items() if k in ("target", "candidates", "set")})
        return
    notes(st)
    status(f"locate {goal.name}", result.ran, store)
    out.print(tables.locate_table(goal.name, result))
    if result.set:
        out.print(tables.set_sentence(result.set))


@app.command()
def edit(
    store: StoreOpt = DEFAULT_STORE,
    target: Annotated[Optional[Path], typer.Option(help="Target YAML or a bundled target's name; the X-neuron comes from `locate`.")] = None,
    neuron: Annotated[Optional[str], option(EditConfig, "neuron")] = default(EditConfig, "neuron"),
    value: Annotated[Optional[float], option(EditConfig, "value")] = default(EditConfig, "value"),
    start: Annotated[Optional[int], option(EditConfig, "start")] = default(EditConfig, "start"),
    duration: Annotated[Optional[str], option(EditConfig, "duration")] = default(EditConfig, "duration"),
    episodes: Annotated[Optional[int], option(EditConfig, "episodes")] = default(EditConfig, "episodes"),
    max_iterations: Annotated[int, option(EditConfig, "max_iterations")] = default(EditConfig, "max_iterations"),
    tolerance: Annotated[float, option(EditConfig, "tolerance")] = default(EditConfig, "tolerance"),
    bound: Annotated[Optional[float], option(EditConfig, "bound", min=0)] = default(EditConfig, "bound"),
    allow_flip: Annotated[bool, option(EditConfig, "allow_flip", "--allow-flip")] = default(EditConfig, "allow_flip"),
    candidates: Annotated[int, option(EditConfig, "candidates", min=1)] = default(EditConfig, "candidates"),
    heldout: Annotated[int, option(EditConfig, "heldout", min=0)] = default(EditConfig, "heldout"),
    estimator: Annotated[Estimator, option(EditConfig, "estimator")] = Estimator(default(EditConfig, "estimator")),
    force: ForceOpt = False,
    policy: PolicyOverride = None,
    as_json: JsonOpt = False,
    plot: Annotated[Optional[Path], typer.Option("--plot", help="Write the attributes over time, edited vs not (PNG).")] = None,
    video: VideoOpt = None,
    trust_policy_code: TrustOpt = False,
) -> None:
    """Find the value added to the X-neuron so that the agent does the target: a bounded search, judged on held-out episodes.

    The target's candidates are the ones `locate` found; where it has not been located yet, it is located first
    with locate's defaults."""
    trust(trust_policy_code)
    from xneuron_cli.config import load_target, validated
    from xneuron_cli.method.edit import edit as run
    from xneuron_cli.sim.units import Runtime

    goal = load_target(target) if target else None
    if duration not in (None, "end") and not duration.isdigit():
        raise XNeuronError(f"--duration {duration!r} is not a number of steps or 'end'")
    held = duration if duration in (None, "end") else int(duration)
    config = validated(EditConfig, neuron=neuron, value=value, start=start, duration=held, episodes=episodes, max_iterations=max_iterations,
                       tolerance=tolerance, bound=bound, allow_flip=allow_flip, candidates=candidates, heldout=heldout,
                       estimator=estimator.value)  # fmt: skip
    st = open_store(store)
    # the rounds' number is known only at the end (each candidate down the ranking until one reaches the target)
    with bar("edit (search rounds)", None if value is None else 1, unit="rounds") as progress:
        result = run(st, goal, config, Runtime(force=force, policy=policy, progress=progress))
    _edit_outputs(open_store(store), result, plot, video, policy)
    if as_json:  # the record as the store keeps it: every field, written once (store/records.py: EditResult)
        print_json(result.to_json())
        return
    notes(st)
    status(f"edit {result.target or result.neuron}", result.ran, store)
    out.print(tables.edit_sentence(result), highlight=False, soft_wrap=True)
    if result.share is not None:
        out.print(result.SHARE_MEANING, highlight=False, soft_wrap=True)
    out.print(tables.edit_table(result))


def _edit_outputs(st, result, plot: Path | None, video: Path | None, policy: str | None) -> None:
    """The edit's PNG and mp4, if asked for; messages go to stderr so ``--json`` stays parseable."""
    if plot is not None:
        from xneuron_cli.outputs.plots import edit_plot

        err.print(f"wrote {edit_plot(st, result.step, plot)}", highlight=False)
    if video is not None:
        from xneuron_cli.outputs.video import edit_video

        err.print(f"wrote {edit_video(st, result.step, video, policy)}", highlight=False)


@app.command()
def report(
    store: StoreOpt = DEFAULT_STORE,
    out_file: Annotated[Path, option(ReportView, "out", "--out")] = default(ReportView, "out"),
    top: Annotated[int, option(ReportView, "top")] = default(ReportView, "top"),
    as_json: JsonOpt = False,
) -> None:
    """Write one self-contained HTML report: summary, sortable neuron table, radar charts, locate and edit results (each
    edit's status and every attribute's change), Policy Dissection's matches and how each step was made."""
    from xneuron_cli.outputs.report import report_data, write_report

    st = open_store(store)
    path = write_report(st, out_file, top)
    if as_json:
        print_json({"out": str(path), "bytes": path.stat().st_size, **report_data(st)})
        return
    out.print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB); open it in a browser, it needs no network", highlight=False)


@app.command()
def dissect(
    store: StoreOpt = DEFAULT_STORE,
    window: Annotated[int, option(DissectConfig, "window", min=4)] = default(DissectConfig, "window"),
    faithful: Annotated[bool, option(DissectConfig, "faithful", "--faithful")] = default(DissectConfig, "faithful"),
    force: ForceOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """The Policy Dissection baseline: match each attribute to the neuron with the nearest spectrum."""
    from xneuron_cli.baselines.dissect import dissect as run
    from xneuron_cli.config import validated
    from xneuron_cli.sim.units import Runtime

    result = run(open_store(store), validated(DissectConfig, window=window, faithful=faithful), Runtime(force=force))
    if as_json:
        print_json(result.to_json())
        return
    status("dissect", result.ran, store)
    out.print(tables.dissect_table(result))
