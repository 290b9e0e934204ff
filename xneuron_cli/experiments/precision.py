"""Do edits land the asked change on episodes they were not tuned on? The table of docs/precise-edits.md.

For every (policy, target) pair of a precision file (``examples/precision.yaml``): the ordinary pipeline
(rollout, intervene, interpret, locate) on one run store per policy, then ``edit`` with its defaults (the
bounded search, candidates down the ranking, held-out judging) and the pair's edit window, short (10
steps) or sustained (to the episodes' end). A case with ``units: [neurons, features]`` is run again on a
copy of its rollout whose units are a sparse autoencoder's features. Each row reports the status, the value against its bound, the
share of the target on the tuning episodes and on the held-out ones, and held-out falls or crashes; the
summary counts the pairs that meet the precise-edits bar, and compares the two estimates of e*.

    make precise-edits   # python -m xneuron_cli.cli.precise_edits examples/precision.yaml --out runs/precision --markdown docs/precise-edits.md
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field

from xneuron_cli.config import EditConfig, FeaturesConfig, InterveneConfig, LocateConfig, RolloutConfig, _Config, load_target, read_model
from xneuron_cli.errors import XNeuronError
from xneuron_cli.method.directions import unit_index, unit_lengths
from xneuron_cli.method.edit import edit
from xneuron_cli.method.features import features
from xneuron_cli.method.interpret import interpret
from xneuron_cli.method.intervene import intervene
from xneuron_cli.method.locate import locate
from xneuron_cli.method.rollout import rollout
from xneuron_cli.store import Store, to_jsonable

#: What a reached pair's held-out share must lie in (the issue's bar).
HELDOUT_BAND = (0.75, 1.25)


class PrecisionCase(_Config):
    """One policy on its env, with the targets it is edited for and the edit window."""

    policy: str
    env: str
    env_kwargs: dict[str, Any] = {}
    targets: list[str] = Field(min_length=1, description="target files, relative to the precision file")
    start: int = Field(default=50, ge=0)
    duration: int | Literal["end"] = 10
    steps: int | None = Field(default=None, gt=1, description="the rollout's steps for this policy (default: the file's)")
    requires: str | None = Field(default=None, description="a path that must exist (../shared): the case is skipped without it")
    units: list[Literal["neurons", "features"]] = Field(default=["neurons"], min_length=1, description="what is edited: "
                                                        "neurons, and the features of a sparse autoencoder (its own store)")  # fmt: skip
    twins: bool = Field(default=False, description="locate with twins (a mirror-equivariant policy: docs/method.md, 'Twins')")
    candidates: int | None = Field(default=None, gt=0, description="this case's located candidates (default: the file's)")


class PrecisionFile(_Config):
    episodes: int = Field(default=4, gt=0)
    steps: int = Field(default=200, gt=1)
    seed: int = Field(default=0, ge=0)
    window: int = Field(default=1, ge=0)
    repeats: int = Field(default=4, gt=0)
    candidates: int = Field(default=3, gt=0, description="located candidates edit tries down the ranking (edit's default: 3)")
    cases: list[PrecisionCase] = Field(min_length=1)


def run(path: str | Path, out: str | Path, require_shared: bool = False) -> dict:
    """Every pair of the precision file, each run through the pipeline into ``out/<policy>``; the rows and summary."""
    path, out = Path(path), Path(out)
    spec = read_model(path, PrecisionFile, "precision file", "see examples/precision.yaml", "with cases: [...]")
    rows, skipped, started = [], [], time.perf_counter()
    for case in spec.cases:
        if case.requires and not Path(case.requires).exists():
            if require_shared:
                raise XNeuronError(f"{case.requires} is absent (the precision file needs it for {case.policy})")
            skipped.append(case.policy)
            continue
        steps = case.steps or spec.steps
        name = Path(case.policy).stem + (f"-{Path(case.env).name}" if case.policy.endswith(".npz") else "") + f"-T{steps}"
        store = Store(out / name.replace(":", "-"))
        rollout(store, RolloutConfig(env=case.env, env_kwargs=case.env_kwargs, episodes=spec.episodes, steps=steps, seed=spec.seed),
                case.policy)  # fmt: skip
        for units in case.units:
            run_store = store if units == "neurons" else _units_store(store, units)
            intervene(run_store, InterveneConfig(window=spec.window, repeats=spec.repeats, seed=spec.seed, units=units))
            interpret(run_store)
            for target_file in case.targets:
                target = load_target(path.parent / target_file)
                suffix = "" if case.duration != "end" else ".sustained"
                named = target.model_copy(update={"name": target.name + suffix})
                budget = case.candidates or spec.candidates
                locate(run_store, named, LocateConfig(top=budget, twins=case.twins and units == "neurons"))
                result = edit(run_store, named, EditConfig(start=case.start, duration=case.duration, candidates=budget))
                rows.append(_row(case, target, result, units, _offset_norm(run_store, result)) | {"candidates": budget})
    seconds = round(time.perf_counter() - started, 1)
    summary = summarise([r for r in rows if r["units"] == "neurons"])
    return to_jsonable({"rows": rows, "summary": summary, "units": compare_units(rows), "skipped": skipped, "seconds": seconds,
                        "episodes": spec.episodes, "candidates": spec.candidates, "seed": spec.seed, "window": spec.window,
                        "repeats": spec.repeats})  # fmt: skip


def _units_store(store: Store, units: str) -> Store:
    """``<store>-features``: the policy's rollout (copied, the same arrays) and its sparse autoencoder's features."""
    other = Store(store.path.with_name(f"{store.path.name}-{units}"))
    if "rollout" not in other.root:
        other.copy_step(store, "rollout")
    features(other, FeaturesConfig())
    return other


def _offset_norm(store: Store, result: dict) -> float:
    """|e v|: how far the returned edit moves the activations (|e| for a neuron), to compare edits of any unit."""
    return abs(result["value"]) * float(unit_lengths(store)[unit_index(store, result["neuron"])])


def _own_budgets(rows: list[dict], default: int) -> str:
    """The text naming the cases that search another number of candidates than the file's."""
    own = sorted({(Path(r["policy"]).name, r["candidates"]) for r in rows if r.get("candidates", default) != default})
    return "".join(f" ({n} for `{p}`)" for p, n in own)


def _row(case: PrecisionCase, target, result: dict, units: str = "neurons", offset: float | None = None) -> dict:
    fall_ok = bool(target.success and not target.success.no_failure)
    return {
        "policy": case.policy, "env": case.env, "target": target.name, "units": units, "offset": offset,
        "start": result["start"], "duration": result["duration"],
        "sustained": case.duration == "end", "status": result["status"], "rank": result["rank"], "tried": len(result["tried"]),
        "neuron": result["neuron"], "value": result["value"], "bound": result["bound"], "share": result["share"],
        "heldout_share": result["heldout_share"], "heldout_ended": result["heldout_ended"], "heldout_episodes": result["heldout_episodes"],
        "fall_ok": fall_ok, "estimates": result["estimates"], "iterations": result["iterations"],
    }  # fmt: skip


def meets_bar(row: dict) -> bool:
    """Reached on the tuning episodes, held-out share in the band, and no held-out fall or crash (unless asked for)."""
    lo, hi = HELDOUT_BAND
    held = row["heldout_share"]
    return row["status"] == "reached" and held is not None and lo <= held <= hi and (row["fall_ok"] or not row["heldout_ended"])


def summarise(rows: list[dict]) -> dict:
    """The counts the precise-edits bar asks for, and how near each estimate lands to the value found (e*)."""
    reached = [r for r in rows if r["status"] == "reached"]
    estimates = {}
    for kind in ("paper", "projected"):
        errors = [abs(np.log(r["estimates"][kind] / r["value"])) for r in reached
                  if kind in r["estimates"] and np.isfinite(r["estimates"][kind]) and r["estimates"][kind] * r["value"] > 0]  # fmt: skip
        wrong_sign = sum(1 for r in reached if kind in r["estimates"] and r["estimates"][kind] * r["value"] <= 0)
        estimates[kind] = {
            "pairs": len(errors), "wrong_sign": wrong_sign,
            "median_abs_log_ratio": float(np.median(errors)) if errors else None,
            "within_factor_2": float(np.mean([e <= np.log(2) for e in errors])) if errors else None,
        }  # fmt: skip
    return {
        "pairs": len(rows),
        "reached": len(reached),
        "within_bound": sum(abs(r["value"]) <= r["bound"] * (1 + 1e-12) for r in rows),
        "heldout_in_band": sum(meets_bar(r) for r in rows),
        "heldout_falls": sum(1 for r in reached if r["heldout_ended"] and not r["fall_ok"]),
        "estimates": estimates,
    }


def compare_units(rows: list[dict]) -> dict | None:
    """Feature edits against neuron edits on the pairs (policy, window, target) edited both ways: how many each
    reaches and holds out in the band, and for the pairs both reach, the median ratio of their offsets |e v|."""
    key = lambda r: (r["policy"], r["env"], r["start"], r["duration"], r["target"])  # noqa: E731
    by = {u: {key(r): r for r in rows if r["units"] == u} for u in ("neurons", "features")}
    both = sorted(set(by["neurons"]) & set(by["features"]))
    if not both:
        return None
    counts = {u: {"reached": sum(by[u][k]["status"] == "reached" for k in both), "heldout_in_band": sum(meets_bar(by[u][k]) for k in both)}
              for u in by}  # fmt: skip
    ratios = [by["features"][k]["offset"] / by["neurons"][k]["offset"] for k in both
              if by["features"][k]["status"] == by["neurons"][k]["status"] == "reached" and by["neurons"][k]["offset"]]  # fmt: skip
    return {"pairs": len(both), **counts, "both_reached": len(ratios), "median_offset_ratio": float(np.median(ratios)) if ratios else None}


def markdown(result: dict, command: str) -> str:
    rows, s = result["rows"], result["summary"]
    lo, hi = HELDOUT_BAND
    lines = [
        "# Precise edits: the bounded search on every policy",
        "",
        f"Generated by `{command}` in {result['seconds'] / 60:.1f} min (2 cores). For each policy: a rollout of "
        f"{result['episodes']} episodes (seed {result.get('seed', 0)}), intervene w = {result.get('window', 1)} with "
        f"{result.get('repeats', 4)} moments per episode, interpret, locate (top {result.get('candidates', 3)}); "
        "then `xneuron edit` with its defaults: the search bounded by 10 x max(i, q99 |h_n|) (for a feature, its offset "
        "|e v| bounded alike) on the located sign, up to "
        f"{result.get('candidates', 3)} candidates down the ranking{_own_budgets(rows, result.get('candidates', 3))}, tuned on the {result['episodes']} recorded episodes and judged on "
        f"{max((r['heldout_episodes'] for r in rows), default=4)} fresh held-out episodes. Short edits last about half a second of simulated time (10 steps of the Ants, HalfCheetah "
        "and the car, 50 of Walker2d, 25 of BipedalWalker); sustained ones (`.sustained`) run from the edit's start to "
        "the episodes' end. The window column gives the steps. Share: the achieved change along the target, "
        "<change, target> / |target|^2, over the edit window.",
        "",
        f"- pairs: **{s['pairs']}**; `reached` on the tuning episodes: **{s['reached']}** ({s['reached'] / max(s['pairs'], 1):.0%}); "
        f"every returned |e| within its bound: **{s['within_bound']} of {s['pairs']}**",
        f"- reached, held-out share in [{lo}, {hi}] and no held-out fall or crash: **{s['heldout_in_band']}** "
        f"({s['heldout_in_band'] / max(s['pairs'], 1):.0%} of all pairs); reached pairs with a held-out fall or crash: {s['heldout_falls']}",
    ]
    if result["skipped"]:
        lines.append(f"- skipped (their files are absent): {', '.join(result['skipped'])}")
    u = result.get("units")
    if u:
        f, n = u["features"], u["neurons"]
        ratio = "—" if u["median_offset_ratio"] is None else f"{u['median_offset_ratio']:.2f}"
        lines += [
            f"- features against neurons (the counts above are the neurons'), on the {u['pairs']} pairs edited both ways: "
            f"reached **{f['reached']}** against {n['reached']}; held out in the band **{f['heldout_in_band']}** against "
            f"{n['heldout_in_band']}; on the {u['both_reached']} pairs both reach, the feature edit's offset |e v| is a median "
            f"{ratio} x the neuron edit's"
        ]
    lines += [
        "",
        "The rows of neurons first, then those of features (a feature's `e` moves the activations by |e v|, column offset).",
        "",
        "| policy | env | target | window | status | candidate | unit | e | bound | offset | share (tuning) | share (held-out) | held-out falls |",
        "| --- | --- | --- | --- | --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in sorted(rows, key=lambda r: r["units"] != "neurons"):  # stable: each kind in the file's order
        held = "—" if r["heldout_share"] is None else f"{r['heldout_share']:.2f}"
        window = f"{r['start']}-{r['start'] + r['duration'] - 1}"
        lines.append(
            f"| `{Path(r['policy']).name}` | `{r['env']}` | {r['target']} | {window} | {r['status']} | {r['rank']} of {r['tried']} | "
            f"{r['neuron']} | {r['value']:+.3g} | {r['bound']:.3g} | {r['offset']:.3g} | {r['share']:.2f} | {held} | "
            f"{r['heldout_ended']}/{r['heldout_episodes']} |"
        )
    e = s["estimates"]
    lines += [
        "",
        "## The estimate of e*",
        "",
        "On the reached pairs, how far each estimate lands from the value the search found (|log(ê / e*)|: 0 is exact, "
        "0.69 a factor of 2), over the pairs where the estimate has the sign of e*:",
        "",
        "| estimate | pairs | median abs log ratio | within a factor of 2 | wrong sign |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for kind, label in (("paper", "paper: i ‖Δ‖ / I_n"), ("projected", "projected: i ‖Δ‖² / ⟨I_n, Δ⟩")):
        k = e[kind]
        median = "—" if k["median_abs_log_ratio"] is None else f"{k['median_abs_log_ratio']:.2f}"
        within = "—" if k["within_factor_2"] is None else f"{k['within_factor_2']:.0%}"
        lines.append(f"| {label} | {k['pairs']} | {median} | {within} | {k['wrong_sign']} |")
    return "\n".join(lines) + "\n"
