"""The control experiments of a suite: each method's commands (from its chosen candidates, or re-tuned as sustained
edits, or Policy Dissection's heading PID), run through shared control (Fig. 3) or the checkpoint course (Table I)
and cached in the suite's results store; and Policy Dissection's commands straight from a ``dissect`` step."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from xneuron_cli.baselines.dissect import matches
from xneuron_cli.commands.files import DEFAULT_HOLD, CommandsFile, assign_keys, message
from xneuron_cli.config import Course, CoursePid, CourseTune, EditConfig, LocateConfig, Method, SharedControl, Suite, Target
from xneuron_cli.errors import XNeuronError, step_call
from xneuron_cli.experiments import course, shared_control
from xneuron_cli.experiments.commanders import HeadingPID
from xneuron_cli.experiments.locating import edit_text, located_name, variant
from xneuron_cli.method.edit import edit
from xneuron_cli.method.effects import target_vector
from xneuron_cli.method.locate import locate
from xneuron_cli.method.runner import EditRunner
from xneuron_cli.method.search import drive_many, searcher
from xneuron_cli.neurons import flat_index
from xneuron_cli.sim.pair import open_from_store
from xneuron_cli.sim.units import default_workers
from xneuron_cli.store import Store, to_jsonable
from xneuron_cli.store.records import DISSECT, ROLLOUT, InterveneInfo, LocateInfo, RolloutInfo
from xneuron_cli.store.steps import Step, run_step

#: The experiments a suite may hold, by the name of their block (and of their group in the results store).
KINDS = ("shared_control", "course")


def by_preference(cell: dict) -> list[dict]:
    """A cell's candidates in the order a method would use them: those that evoked the behaviour first, each
    group by rank."""
    return [c for c in cell["candidates"] if c["evoked"]] + [c for c in cell["candidates"] if not c["evoked"]]


def chosen(cell: dict) -> dict:
    """The candidate a method uses for a command: its best-ranked one that evoked the behaviour, else its top one."""
    return by_preference(cell)[0]


def _evaluated(suite: Suite, method: Method, table: dict, names: dict[str, str]) -> list[tuple[str, str]]:
    """The (command, behaviour) pairs of a control block, each behaviour one the suite evaluates for ``method``."""
    for command, behaviour in names.items():
        if behaviour not in table[method.name]:
            raise XNeuronError(f"suite {suite.name}: command {command} names behaviour {behaviour!r}, which the suite does not evaluate")
    return list(names.items())


def method_commands(suite: Suite, method: Method, store: Store, table: dict, names: dict[str, str]) -> CommandsFile:
    """A commands file of ``method``'s edits: command name -> the behaviour whose chosen candidate it applies."""
    info = RolloutInfo.read(store)
    keys = assign_keys(list(names), {})
    commands = {}
    for command, behaviour in _evaluated(suite, method, table, names):
        c = chosen(table[method.name][behaviour])
        commands[command] = {
            "key": keys[command],
            "hold": suite.edit.duration,
            "edits": _edits(store, method, behaviour, c),
            "description": f"{method.name}: {behaviour} ({', '.join(c['neurons'])}, {edit_text(c)})",
        }
    return CommandsFile(env=info.env, policy_fingerprint=info.policy_fingerprint, commands=commands)


def _edits(store: Store, method: Method, behaviour: str, c: dict) -> list[dict]:
    if c["mode"] == "set":
        return [{"neuron": c["neurons"][0], "value": c["value"] + c["base"], "mode": "set"}]
    if len(c["neurons"]) == 1:
        return [{"neuron": c["neurons"][0], "value": c["value"]}]
    located = LocateInfo.read(store, located_name(behaviour, method)).set
    magnitude, names = InterveneInfo.read(store).magnitude, RolloutInfo.read(store).neuron_names
    return [{"neuron": names[j], "value": c["value"] * magnitude * k} for j, k in zip(located.index, located.coefficient)]


def _control_methods(suite: Suite, block: SharedControl | Course, stores: dict[str, Store], table: dict, behaviours: list[Target],
                     results: Store | None = None, force: bool = False) -> dict[str, Any]:  # fmt: skip
    """The methods of a shared-control or course block, the original policy first.

    A course block may ask for ``tune: {start, duration, candidates}``: each method's commands are then re-tuned
    on that window as sustained edits (X-neuron: the pipeline's ``edit`` down the located ranking into its store;
    Policy Dissection and random: the same bounded search down their own candidates), held while the commander
    wants them. ``pid: {method, kp, ki, kd}`` adds that method's heading-PID row (Policy Dissection's tracking mode).
    """
    tune = block.tune if isinstance(block, Course) else None
    pid = block.pid if isinstance(block, Course) else None
    by_name = {m.name: m for m in suite.methods}
    methods: dict[str, Any] = {"original": None}
    for name in [*block.methods, *([pid.method] if pid else [])]:
        if name not in by_name:
            raise XNeuronError(f"suite {suite.name}: shared control names method {name!r}, which is not among the suite's methods")
    for name in block.methods:
        method, store = by_name[name], stores[variant(by_name[name])]
        if tune:
            methods[name] = sustained_commands(suite, method, store, table, block.commands, tune, behaviours, results, force)
        else:
            methods[name] = method_commands(suite, method, store, table, block.commands)
    if pid:
        method = by_name[pid.method]
        methods[f"{pid.method} (PID)"] = heading_pid(suite, method, stores[variant(method)], table, block.commands, pid)
    return methods


def heading_pid(suite: Suite, method: Method, store: Store, table: dict, names: dict[str, str], options: CoursePid) -> HeadingPID:
    """Policy Dissection's tracking mode on the course: a PID on the heading error overwrites its turn-left neuron
    (its chosen candidate for the turn_left command's behaviour), around the neuron's rollout mean."""
    role = next((r for r in ("turn_left", "turn_left_sharp") if r in names), None)
    if role is None:
        raise XNeuronError(f"suite {suite.name}: the pid row needs a turn_left command to take its neuron from")
    c = chosen(table[method.name][names[role]])
    gains = {k: float(v) for k, v in options.model_dump(include={"kp", "ki", "kd"}).items() if v is not None}
    index = flat_index(c["neurons"][0], RolloutInfo.read(store).layer_sizes)
    base = c["base"] if c["base"] is not None else 0.0
    return HeadingPID(c["neurons"][0], index, base, int(c["sign"]), float(c["bound"]), **gains)


def sustained_commands(suite: Suite, method: Method, store: Store, table: dict, names: dict[str, str], tune: CourseTune,
                       behaviours: list[Target], results: Store | None, force: bool) -> CommandsFile:  # fmt: skip
    """``method``'s course commands re-tuned as sustained edits on the window ``tune`` (see :func:`_control_methods`)."""
    info = RolloutInfo.read(store)
    keys = assign_keys(list(names), {})
    commands, reached = {}, {}
    for command, behaviour in _evaluated(suite, method, table, names):
        target = next(b for b in behaviours if b.name == behaviour)
        if method.kind == "xneuron" and method.neurons == 1:
            # a ranking replaced (evaluate --update) takes its edit with it (Store.remove: dependents), so this searches anew
            located = course_located(store, target, method, tune)
            result = edit(store, located, EditConfig(start=tune.start, duration=tune.duration, candidates=tune.candidates))
            edits, status = [{"neuron": n, "value": v} for n, v in result.edits.items()], result.status
            text = ", ".join(f"{n} += {v:.3g}" for n, v in result.edits.items()) + f" ({status})"
        else:
            c, value, status = _tuned_value(suite, method, store, target, table[method.name][behaviour], tune, results, force)
            c = c | {"value": value}
            edits, text = _edits(store, method, behaviour, c), f"{', '.join(c['neurons'])}, {edit_text(c)} ({status})"
        commands[command] = {"key": keys[command], "sustained": True, "edits": edits, "description": f"{method.name}: {behaviour}, {text}"}
        reached[command] = status == "reached"
    # a command whose tuning did not reach its target is left out (a human would not use a turn that does not
    # turn), unless none reached: then all are kept, so the row still runs
    usable = {k: v for k, v in commands.items() if reached[k]}
    return CommandsFile(env=info.env, policy_fingerprint=info.policy_fingerprint, commands=usable or commands)


def course_located(store: Store, target: Target, method: Method, tune: CourseTune) -> Target:
    """An X-neuron row's course target (``<behaviour>[.twins].course``), located as the row locates (its sign
    option and twins), its top ``tune.candidates`` kept for the sustained re-tune."""
    located = target.model_copy(update={"name": f"{located_name(target.name, method)}.course"})
    locate(store, located, LocateConfig(top=tune.candidates, signed=method.signed, twins=method.twins))
    return located


def is_course_step(step: str) -> bool:
    """A course re-tune's step in a suite's store (``locate/<name>.course``, ``edit/<name>.course``)."""
    return step.endswith(".course")


def _tuned_value(suite: Suite, method: Method, store: Store, target: Target, cell: dict, tune: CourseTune, results: Store | None,
                 force: bool) -> tuple[dict, float, str]:  # fmt: skip
    """The bounded search on the sustained window ``tune`` of a row's own candidates (Policy Dissection's
    overwrites, random's draws, a set's scale), in :func:`by_preference`'s order (the evoked ones first), until one
    reaches: at most ``tune.candidates``, the budget an X-neuron row's ``edit`` has down its ranking, so the
    controls are not searched less. Cached in ``results``; returns (candidate, value, status)."""
    info = RolloutInfo.read(store)
    start = tune.start
    duration = info.steps - start if tune.duration == "end" else int(tune.duration)
    tried = by_preference(cell)[: tune.candidates]

    def search() -> dict:
        found = {}
        for k, c in enumerate(tried):
            value, status = _search_one(suite, method, store, target, c, start, duration)
            if k == 0 or status == "reached":
                found = {"index": k, "value": value, "status": status}
            if status == "reached":
                break
        return found

    if results is None:
        got = search()
    else:
        step = course_tuning_step(method, target)
        config = {"candidates": tried, "tune": {"start": start, "duration": duration}, "rollout": info.config}
        run_step(results, Step(step, to_jsonable(config), lambda group, status: {"result": search()}), force)
        got = results.group(step).attrs["result"]
    return tried[got["index"]], got["value"], got["status"]


def _search_one(suite: Suite, method: Method, store: Store, target: Target, c: dict, start: int, duration: int) -> tuple[float, str]:
    roll = store.group(ROLLOUT)
    info = RolloutInfo.of(roll)
    vector = target_vector(target, info.attribute_names, info.env)
    lengths = roll["length"][:]
    usable = [s for s in range(len(lengths)) if lengths[s] >= start + duration][: suite.edit.episodes]
    if not usable:
        raise XNeuronError(f"no recorded episode lasts {start + duration} steps; use an earlier course tune start")
    neuron_names = info.neuron_names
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


def course_tuning_step(method: Method, target: Target) -> str:
    """The results store's group of one method's sustained re-tuning for one behaviour."""
    return f"course-tuning/{method.name}/{target.name}"


def evaluate_control(
    suite: Suite, kind: str, stores: dict[str, Store], table: dict, results: Store, force: bool = False,
    video: Path | None = None, behaviours: list[Target] | None = None,
) -> list[dict] | None:  # fmt: skip
    """Rows of ``shared_control.drive`` (kind ``shared_control``) or ``course.course`` (kind ``course``), cached in
    ``results``; the course's paths are kept as arrays ``course/paths_<k>`` (one per row), and ``video`` films the
    block's ``video`` method's first episode. ``behaviours`` are the suite's (a course block's ``tune`` re-tunes them)."""
    block = getattr(suite, kind)
    if block is None:
        return None
    methods = _control_methods(suite, block, stores, table, behaviours or [], results, force)
    if isinstance(block, Course) and block.tune:  # a held turn is given only within the kind of window it was tuned on
        window = suite.rollout.steps - block.tune.start if block.tune.duration == "end" else block.tune.duration
        unset = {"max_hold": window, "command_from": block.tune.start}
        block = block.model_copy(update={k: v for k, v in unset.items() if getattr(block, k) is None})
    described = {k: v.model_dump() if hasattr(v, "model_dump") else (vars(v) if v is not None else None) for k, v in methods.items()}
    config = {"block": block.model_dump(exclude_unset=True), "commands": described, "policy": suite.policy}

    def compute(group, status: str) -> dict:
        if kind == "shared_control":
            rows = shared_control.drive(suite.policy, methods, block, workers=default_workers(shared_control.DRIVE_ENV))
        else:
            filmed = (block.video, video) if block.video and video is not None else None
            # one process per core: a course episode is one env stepped alone (default_workers' 1 for MuJoCo
            # is for lockstep branches, which use every core in threads)
            rows = course.course(suite.policy, methods, block, env=suite.env, env_kwargs=suite.env_kwargs, video=filmed,
                                 workers=os.cpu_count() or 1)  # fmt: skip
        for k, row in enumerate(rows):
            paths = row.pop("paths", None)
            if paths:
                longest = max(len(p) for p in paths)
                padded = np.full((len(paths), longest, 2), np.nan)
                for e, p in enumerate(paths):
                    padded[e, : len(p)] = p
                results.array(group, f"paths_{k}", padded.shape, padded.shape, "float64", np.nan)[...] = padded
        return {"rows": to_jsonable(rows)}

    run_step(results, Step(kind, to_jsonable(config), compute), force)
    return results.group(kind).attrs["rows"]


def course_paths(results: Store, rows: list[dict]) -> list[np.ndarray]:
    """Each course row's paths (E, T, 2), NaN after an episode's end, as :func:`evaluate_control` kept them."""
    group = results.group("course")
    return [group[f"paths_{k}"][:] for k in range(len(rows))]


# -- Policy Dissection's commands from a dissect step ------------------------------------------------------------

#: Policy Dissection's commands: command -> (the attribute whose matched neuron it sets, the wanted direction).
DISSECTION_DRIVE = {
    "turn_left": ("yaw_rate", 1),
    "turn_right": ("yaw_rate", -1),
    "accelerate": ("acceleration", 1),
    "decelerate": ("acceleration", -1),
}


def dissection_commands(
    store: Store, wanted: Mapping[str, tuple[str, int]] = DISSECTION_DRIVE, stds: float = 3.0, hold: int = DEFAULT_HOLD
) -> CommandsFile:
    """Policy Dissection's commands from ``store/dissect``: each sets its attribute's matched neuron.

    The value is the neuron's rollout mean + direction x sign x ``stds`` x its std (sign: the match's
    phase sign), a stand-in for the searched value the baseline tunes by trial and error.
    """
    if not store.has(DISSECT):
        raise XNeuronError(f"{store.path} has no dissect step; run `{step_call('dissect', store=store.path)}` first")
    matched = {m["attribute"]: m for m in matches(store)["matches"]}
    info = RolloutInfo.read(store)
    acts = store.group(ROLLOUT)["activations"][:].reshape(-1, len(info.neuron_names))
    acts = acts[~np.isnan(acts).any(axis=1)]
    keys = assign_keys(list(wanted), {})
    commands = {}
    for name, (attribute, direction) in wanted.items():
        if attribute not in matched:
            raise XNeuronError(f"command {name}: {store.path} has no attribute {attribute!r}; it has {', '.join(matched)}")
        m = matched[attribute]
        value = float(acts[:, m["index"]].mean() + direction * m["sign"] * stds * acts[:, m["index"]].std())
        commands[name] = {
            "key": keys[name], "hold": hold, "edits": [{"neuron": m["neuron"], "value": value, "mode": "set"}],
            "description": f"Policy Dissection: {attribute} neuron {m['neuron']} = mean {'+' if direction * m['sign'] > 0 else '-'} {stds:g} std",
        }  # fmt: skip
    try:
        return CommandsFile(env=info.env, policy_fingerprint=info.policy_fingerprint, commands=commands)
    except ValidationError as exc:
        raise XNeuronError(message(exc)) from None
