"""The other tools: ``evaluate`` (the paper's comparisons), ``envs`` and ``policies`` (what there is), ``train`` (the
locomotion zoo), ``commands`` (a commands file from a store's edits) and ``play`` (shared control)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape

from xneuron_cli.cli import tables
from xneuron_cli.cli.app import DEFAULT_STORE, Algo, JsonOpt, StoreOpt, TrustOpt, app, bar, open_store, option, out, print_json, trust
from xneuron_cli.config import EvaluateRun, PlayConfig, TrainConfig, default
from xneuron_cli.errors import XNeuronError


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
    force: Annotated[bool, typer.Option("--force", help="Recompute every result (the suite's stores stay).")] = False,
    update: Annotated[
        bool, typer.Option("--update", help="Recompute only the results whose settings changed; the rest stay cached.")
    ] = False,
    jobs: Annotated[int, option(EvaluateRun, "jobs", min=1)] = default(EvaluateRun, "jobs"),
    as_json: JsonOpt = False,
    trust_policy_code: TrustOpt = False,
) -> None:
    """The paper's comparisons: locating success and fine-tuning cost of Policy Dissection and X-neuron."""
    trust(trust_policy_code)
    from xneuron_cli.experiments.suites import evaluate_suites
    from xneuron_cli.experiments.tables import check_filled, write_markdown

    if preamble is not None and not preamble.is_file():
        raise XNeuronError(f"--preamble {preamble} does not exist; pass a Markdown file or leave it out")
    with bar("evaluate", unit="suites" if jobs > 1 and len(suites) > 1 else "steps") as progress:
        summaries = evaluate_suites(suites, out_dir, force, progress, smoke, update, jobs)
    if check:
        for summary in summaries:
            check_filled(summary)
    if markdown:
        write_markdown(summaries, markdown, preamble)
    if as_json:
        print_json(summaries)
        return
    for result in summaries:
        out.print(tables.locating_table(result))
        if result["replaced"]:
            out.print(f"{result['suite']}: recomputed {len(result['replaced'])} result(s) whose settings changed")
        out.print(f"results: {Path(result['out']) / 'results.md'} (tables and plots), store {Path(result['out']) / 'results'}")
    if markdown:
        out.print(f"markdown: {markdown}")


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
        print_json(rows)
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
    trust(trust_policy_code)
    from xneuron_cli.config import parse_env_kwargs
    from xneuron_cli.policies import BUNDLED, bundled_info
    from xneuron_cli.sim.pair import open_pair

    if path is None:
        rows = bundled_info()
        for r in rows:
            if r["present"]:
                e, p = open_pair(r["env"], {}, r["name"])
                r.update(neurons=p.n_neurons, layer_sizes=p.layer_sizes)
                e.close()
    else:
        spec = env or (BUNDLED[path][1] if path in BUNDLED else None)
        if spec is not None:
            e, p = open_pair(spec, parse_env_kwargs(env_kwargs), path, activation)
            rows = [{"name": path, "env": spec, **p.describe(), "neurons": p.n_neurons}]
            e.close()
        else:  # an SB3 zip (or rl-zoo3 folder) read from its own spaces
            rows = [_describe_file(path, activation)]
    if as_json:
        print_json(rows)
        return
    for r in rows:
        layers = " + ".join(map(str, r.get("layer_sizes", []))) or "?"
        out.print(f"[bold]{escape(r['name'])}[/bold] (env {escape(r['env'])}): {r.get('neurons', '?')} neurons ({layers})")
        if r.get("algorithm"):
            out.print(f"  {r['algorithm']} ({r['policy_class']}), net_arch {r['net_arch']}, activation {r['activation']}; "
                      f"{r['observation_size']} observations, {r['action_size']} actions", highlight=False, soft_wrap=True)  # fmt: skip
        if r.get("normalizer"):
            out.print(f"  observations normalised by {r['normalizer']['file']}", highlight=False, soft_wrap=True)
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
    seed: Annotated[int, option(TrainConfig, "seed")] = default(TrainConfig, "seed"),
    env_kwargs: Annotated[Optional[str], typer.Option(help="JSON kwargs for the env.")] = None,
    eval_every: Annotated[int, option(TrainConfig, "eval_every")] = default(TrainConfig, "eval_every"),
    eval_episodes: Annotated[int, option(TrainConfig, "eval_episodes")] = default(TrainConfig, "eval_episodes"),
    checkpoints: Annotated[Optional[Path], typer.Option(help="Full last model + replay buffer (default <out>.checkpoints).")] = None,
    resume: Annotated[Optional[Path], typer.Option(help="Continue from the checkpoints dir of an earlier run.")] = None,
    checkpoint_every: Annotated[int, option(TrainConfig, "checkpoint_every")] = default(TrainConfig, "checkpoint_every"),
    mirror: Annotated[bool, option(TrainConfig, "mirror")] = default(TrainConfig, "mirror"),
    mirror_buffer: Annotated[bool, option(TrainConfig, "mirror_buffer")] = default(TrainConfig, "mirror_buffer"),
    width: Annotated[int, option(TrainConfig, "width")] = default(TrainConfig, "width"),
    as_json: JsonOpt = False,
) -> None:
    """Train a locomotion policy (2x256 tanh MLP, or --width) with stable-baselines3; keep the best one by evaluation return."""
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
                     checkpoint_every=checkpoint_every, mirror=mirror, mirror_buffer=mirror_buffer, width=width)  # fmt: skip
    best = report["best"]
    if as_json:
        print_json(report)
        return
    out.print(
        f"train: done, best policy (return {best['mean_return']:.1f} at {best['steps']} steps) written to "
        f"{out_file.with_suffix('.zip')}; {report['steps_per_second']:.0f} steps/s; full checkpoint in {report['checkpoints']}"
    )


def _describe_file(path: str, activation: str | None) -> dict:
    """``xneuron policies FILE`` without ``--env``: an SB3 zip described from its own plain text, loaded with its own
    action bounds (so its layers and neurons are listed too)."""
    from xneuron_cli.policies import is_sb3_zip, load_policy, resolve
    from xneuron_cli.policies.loaders import sb3_summary

    file = resolve(path)
    if not (file.suffix == ".zip" and is_sb3_zip(file)):
        raise XNeuronError(f"{path}: only a stable-baselines3 .zip says which env it drives; pass --env, e.g. --env gym:Walker2d-v5")
    summary = sb3_summary(file)
    policy = load_policy(path, summary["action_low"], summary["action_high"], activation=activation)
    summary = {k: v for k, v in summary.items() if k not in ("action_low", "action_high")}
    return {"name": path, "env": "its own spaces", **summary, **policy.describe(), "neurons": policy.n_neurons}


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
    from xneuron_cli.commands.files import commands_from_store, save_commands

    pairs = {}
    for item in _split(keys):
        name, sep, key = item.partition("=")
        if not sep or not name or not key:
            raise XNeuronError(f"--keys {item!r} is not NAME=KEY, e.g. --keys turn_left=a")
        pairs[name] = key
    made = commands_from_store(open_store(store), _split(from_edits) + _split(names), pairs)
    save_commands(made, out_file)
    if as_json:
        print_json({"out": str(out_file), **made.model_dump(exclude_none=True)})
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
    seed: Annotated[int, option(PlayConfig, "seed", min=0)] = default(PlayConfig, "seed"),
    steps: Annotated[int, option(PlayConfig, "steps", min=1)] = default(PlayConfig, "steps"),
    script: Annotated[Optional[Path], typer.Option(help="Play this timed command list, no window (docs/play.md).")] = None,
    record: Annotated[Optional[Path], typer.Option(help="Run record JSON (default: beside the commands' store).")] = None,
    fps: Annotated[Optional[float], typer.Option(help="Window steps per second (default: real time; 0: as fast as possible).", min=0)] = None,
    video: Annotated[Optional[Path], typer.Option("--video", help="With --script: also write the play as FILE.mp4.")] = None,
    trust_policy_code: TrustOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Drive the policy with commands: keys in a live window, or a timed --script headless."""
    trust(trust_policy_code)
    from xneuron_cli.commands.files import load_commands
    from xneuron_cli.commands.play import Setup, play_live, play_script
    from xneuron_cli.config import parse_env_kwargs

    spec = env or load_commands(commands_file).env
    if spec is None:
        raise XNeuronError(f"{commands_file} names no env; pass --env, e.g. --env metadrive-like")
    if video is not None and script is None:
        raise XNeuronError("--video needs --script (a live play is already on screen)")
    setup = Setup(spec, parse_env_kwargs(env_kwargs), policy, commands_file, seed, steps, script)
    rec, rec_path, traces_path = play_script(setup, record) if script else play_live(setup, fps, record)
    if video is not None:
        from xneuron_cli.outputs.video import play_video

        out.print(f"wrote {play_video(rec, traces_path, video)}", highlight=False)
    played = sum(e["steps"] for e in rec["episodes"])
    if as_json:
        print_json({"record": str(rec_path), "traces": str(traces_path), "steps": played, **rec})
        return
    out.print(
        f"play: {played} steps in {len(rec['episodes'])} episode(s), {rec['human_involvement']} commands given; "
        f"record {rec_path}, traces {traces_path}"
    )
