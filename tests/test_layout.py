"""The package's layout holds its rule: imports only go down the layer order, and no modules import each other.

Every module's imports are read from its source (``ast``: lazy imports inside functions and ``TYPE_CHECKING`` blocks
count too). A module's layer is its folder under ``xneuron_cli/`` (``method`` for ``xneuron_cli/method/edit.py``), or
the leaf module itself at the top (``errors``); the package's own ``__init__``/``__main__`` (the public API, ``python
-m xneuron_cli``) sits above everything.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "xneuron_cli"
ROOT = "xneuron_cli"

#: Bottom to top: a module may import from its own layer and the layers before it, never from one after it.
LAYERS = (
    "errors",  # the one exception type users see
    "version",  # the version the store records
    "neurons",  # L:i names
    "config",  # every config and file format, as pydantic models
    "store",  # the zarr run store and the typed records of each step
    "envs",  # environments: attributes, snapshots, lockstep branches (mujoco/, driving/)
    "policies",  # loading policies, hooked neurons
    "sim",  # opening env and policy, snapshots and replays, the branching engine, work units
    "method",  # the paper in order: rollout, intervene, interpret, locate, edit
    "baselines",  # Policy Dissection
    "outputs",  # plots, the HTML report, videos
    "commands",  # commands files, the commanded agent, play, the gym env
    "experiments",  # evaluation suites, judging, tables, stats, commanders, control experiments, precision
    "training",  # training the bundled policies
    "cli",  # the xneuron command
    ROOT,  # the package itself: the public API (__init__) and python -m xneuron_cli (__main__)
)


def modules() -> dict[str, Path]:
    """Every module of the package by dotted name (a package by its own name)."""
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        found[".".join(parts)] = path
    return found


def layer(module: str) -> str:
    parts = module.split(".")
    return ROOT if len(parts) == 1 or parts[1] == "__main__" else parts[1]


def imports(module: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The package's modules ``module`` imports, wherever in its source the import is."""
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the package, up level - 1
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            names = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base for alias in node.names]
        else:
            continue
        for name in names:
            if name == ROOT or name.startswith(ROOT + "."):
                while name not in known and "." in name:  # import a.b.c of module a.b: the module a.b
                    name = name.rsplit(".", 1)[0]
                out.add(name)
    out.discard(module)
    return out


def graph() -> dict[str, set[str]]:
    known = modules()
    return {module: imports(module, path, known) for module, path in known.items()}


def test_every_folder_and_leaf_module_has_a_layer():
    assert {layer(m) for m in modules()} <= set(LAYERS), sorted({layer(m) for m in modules()} - set(LAYERS))


def test_imports_only_go_down():
    order = {name: k for k, name in enumerate(LAYERS)}
    upward = sorted(
        f"{module} ({layer(module)}) imports {target} ({layer(target)})"
        for module, targets in graph().items()
        for target in targets
        if order[layer(target)] > order[layer(module)]
    )
    assert not upward, "imports that go up the layer order:\n" + "\n".join(upward)


def test_no_module_imports_itself_through_others():
    edges = graph()
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []

    def visit(node: str) -> None:  # Tarjan's strongly connected components
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in sorted(edges.get(node, ())):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for node in sorted(edges):
        if node not in index:
            visit(node)
    assert not cycles, f"modules that import each other: {cycles}"


@pytest.mark.parametrize(
    "source, expected",
    [
        ("from xneuron_cli.store import Store", {"xneuron_cli.store"}),
        ("from xneuron_cli.store import records", {"xneuron_cli.store.records"}),
        ("import xneuron_cli.store.zarr_store as z", {"xneuron_cli.store.zarr_store"}),
        ("def f():\n    from xneuron_cli.cli.app import main", {"xneuron_cli.cli.app"}),
        ("from . import records", {"xneuron_cli.store.records"}),
        ("import numpy", set()),
    ],
)
def test_the_checker_reads_every_kind_of_import(tmp_path, source, expected):
    path = tmp_path / "m.py"
    path.write_text(source + "\n")
    assert imports("xneuron_cli.store.m", path, modules()) == expected


def calls_of(path: Path, names: set[str]) -> list[int]:
    """Lines of ``path`` that call a method named in ``names`` (``x.begin(...)``)."""
    return [node.lineno for node in ast.walk(ast.parse(path.read_text(), str(path)))
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in names]  # fmt: skip


def test_only_the_step_runner_begins_and_completes_steps():
    """Lock, cache check, resume and completion live in one place (``store/steps.py``): no step writes its own."""
    callers = {module: calls_of(path, {"begin", "complete"}) for module, path in modules().items()}
    assert {m: lines for m, lines in callers.items() if lines} == {"xneuron_cli.store.steps": callers["xneuron_cli.store.steps"]}
    assert len(callers["xneuron_cli.store.steps"]) == 2


def test_the_call_checker_sees_a_call(tmp_path):
    path = tmp_path / "m.py"
    path.write_text("def f(store):\n    store.begin('x', {})\n    begin = 1\n")
    assert calls_of(path, {"begin", "complete"}) == [2]


#: What an xneuron Env wraps: the gymnasium env and, below it, the simulator's own objects.
SIMULATOR = {"env", "unwrapped", "model", "data"}


def simulator_reaches(path: Path) -> list[int]:
    """Lines of ``path`` that reach past an :class:`~xneuron_cli.envs.Env` (named ``env`` or ``sim``) into what it
    wraps (``env.env``, ``sim.unwrapped.data``) instead of calling its methods."""
    return [node.lineno for node in ast.walk(ast.parse(path.read_text(), str(path)))
            if isinstance(node, ast.Attribute) and node.attr in SIMULATOR and isinstance(node.value, ast.Name)
            and node.value.id in ("env", "sim")]  # fmt: skip


def test_experiments_reach_the_simulator_only_through_env_methods():
    """The control experiments read the road (``DrivingEnv.road``) and the walker (``root_position``, ``root_yaw``,
    ``free_root``) through the Env, so another simulator behind the same methods runs them unchanged."""
    found = {module: lines for module, path in modules().items() if layer(module) == "experiments" and (lines := simulator_reaches(path))}
    assert found == {}


def test_the_simulator_checker_sees_a_reach(tmp_path):
    path = tmp_path / "m.py"
    path.write_text("def f(env, sim, info):\n    a = env.env.road\n    b = sim.model.njnt\n    c = info.env, env.road()\n")
    assert simulator_reaches(path) == [2, 3]


FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")


def flag_texts(path: Path) -> list[tuple[int, str]]:
    """Command-line flags (``--window``) in the string literals of ``path`` a user can see: every string but the
    docstrings (which may say how the CLI spells a field), f-strings included."""
    tree = ast.parse(path.read_text(), str(path))
    docstrings = {id(node.body[0].value) for node in ast.walk(tree)
                  if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body
                  and isinstance(node.body[0], ast.Expr) and isinstance(node.body[0].value, ast.Constant)}  # fmt: skip
    return [(node.lineno, hit) for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings
            for hit in FLAG.findall(node.value)]  # fmt: skip


def test_no_command_line_flag_is_named_outside_the_cli():
    """The library names config fields (``errors.field``); only ``cli/`` knows them as flags."""
    found = {module: hits for module, path in modules().items() if layer(module) not in ("cli", ROOT) and (hits := flag_texts(path))}
    assert found == {}


def test_the_flag_checker_sees_flags_in_strings_but_not_in_docstrings(tmp_path):
    path = tmp_path / "m.py"
    path.write_text('"""Run with --force."""\n\n\ndef f(x):\n    """``--window``."""\n    raise ValueError(f"bad --window {x}; | --- |")\n')
    assert flag_texts(path) == [(6, "--window")]


def command_params() -> dict[str, list]:
    """Every ``xneuron`` command's click parameters, as Typer builds them."""
    import typer

    from xneuron_cli.cli import pipeline, tools  # noqa: F401 (registers the commands)
    from xneuron_cli.cli.app import app

    return {name: command.params for name, command in typer.main.get_command(app).commands.items()}


def config_models() -> dict[str, tuple]:
    """The config models each command's flags come from."""
    from xneuron_cli import config as c

    return {"rollout": (c.RolloutConfig,), "intervene": (c.InterveneConfig,), "interpret": (c.InterpretView,),
            "locate": (c.LocateConfig,), "edit": (c.EditConfig,), "report": (c.ReportView,), "dissect": (c.DissectConfig,),
            "evaluate": (c.EvaluateRun,), "train": (c.TrainConfig,), "play": (c.PlayConfig,), "features": (c.FeaturesConfig,),
            "directions": (c.DirectionsConfig,)}  # fmt: skip


#: Flags that are the command line's own: where a command keeps its store when no --store is given (the library
#: takes a Store), and --help.
CLI_ONLY = {"store", "help"}
#: Fields a flag gives as JSON text: unset (None) is the model's default.
AS_JSON = {"env_kwargs"}


def test_every_cli_default_and_help_is_read_from_a_config_model():
    """A flag that has a default sets a config field: the default and the help are the field's, written once."""
    wrong, models = [], config_models()
    for command, params in command_params().items():
        fields = {name: f for model in models.get(command, ()) for name, f in model.model_fields.items()}
        for p in params:
            name = {"out_file": "out"}.get(p.name, p.name)
            if name in fields:
                f = fields[name]
                value = p.default.value if hasattr(p.default, "value") and not isinstance(p.default, Path) else p.default
                help_text = (f.description or "")[:1].upper() + (f.description or "")[1:] + "."
                unset = (p.required and f.is_required()) or (p.name in AS_JSON and value is None)
                if (value != f.default and not unset) or p.help != help_text:
                    wrong.append(f"{command} {p.opts[0]}: default {value!r} vs {f.default!r}, help {p.help!r} vs {help_text!r}")
            elif not (p.default is None or p.default is False or p.name in CLI_ONLY):
                wrong.append(f"{command} {p.opts[0]}: default {p.default!r} is no config model's")
    assert wrong == []


def test_the_default_checker_knows_every_command_with_settings():
    assert set(config_models()) <= set(command_params())


#: A suite's field that says more than the step's own description (and may narrow its type).
SUITE_WORDING = {"duration"}


def test_a_suite_restates_a_steps_settings_with_the_steps_defaults():
    """A suite's ``rollout`` and ``edit`` blocks are the steps' settings of the same names: the same defaults and
    bounds (a suite may only narrow them), so no default is written twice."""
    from xneuron_cli import config as c

    wrong = []
    for suite_model, step_model in ((c.SuiteRollout, c.RolloutConfig), (c.SuiteEdit, c.EditConfig)):
        for name in suite_model.model_fields.keys() & step_model.model_fields.keys():
            ours, theirs = suite_model.model_fields[name], step_model.model_fields[name]
            if ours.default != theirs.default or not all(m in ours.metadata for m in theirs.metadata):
                wrong.append(f"{suite_model.__name__}.{name}: {ours.default!r} {ours.metadata} vs {theirs.default!r} {theirs.metadata}")
            if name not in SUITE_WORDING and ours.description != theirs.description:
                wrong.append(f"{suite_model.__name__}.{name}: {ours.description!r} vs {theirs.description!r}")
    assert wrong == []
    assert set(c.SuiteEdit.model_fields) - set(c.EditConfig.model_fields) == set()


@pytest.mark.parametrize("steps, episodes, given, expected", [
    (200, 4, {}, (50, 10, 4)),        # T/4, 10 steps, all 4 recorded episodes
    (120, 10, {}, (30, 10, 8)),       # at most 8 tuning episodes
    (12, 2, {}, (3, 9, 2)),           # 10 steps would run past the end: to the end
    (120, 10, {"start": 100, "episodes": 3}, (100, 10, 3)),
])  # fmt: skip
def test_a_suite_resolves_the_edits_computed_defaults_against_its_rollout(steps, episodes, given, expected):
    from xneuron_cli.config import Suite

    suite = Suite(name="s", env="metadrive-like", policy="metadrive-like", behaviours=["b.yaml"], methods=[{"name": "m"}],
                  rollout={"steps": steps, "episodes": episodes}, edit=given)  # fmt: skip
    assert (suite.edit.start, suite.edit.duration, suite.edit.episodes) == expected


def test_the_step_graph_is_declared_once_and_everything_reads_it(tmp_path):
    """The order of steps, what replacing one makes stale and what a step runs first come from ``UPSTREAM``: listed by
    hand here, and a store's step list follows it."""
    from xneuron_cli.store import Store
    from xneuron_cli.store.records import PIPELINE, STEPS, dependents
    from xneuron_cli.store.steps import upstream_of

    assert STEPS == ("rollout", "features", "directions", "intervene", "interpret", "locate", "edit", "dissect")
    assert PIPELINE == ("rollout", "intervene", "interpret", "locate", "edit")
    assert dependents("rollout") == ["features", "directions", "intervene", "interpret", "locate", "edit", "dissect"]
    assert dependents("intervene") == ["interpret", "locate", "edit"] and dependents("dissect") == []
    assert dependents("locate/turn_left") == ["edit/turn_left"] and dependents("edit/turn_left") == []
    assert [upstream_of(s) for s in ("rollout", "interpret", "edit/x", "locate/x", "dissect")] == [None, "intervene", "locate/x", "interpret", "rollout"]
    store = Store(tmp_path / "s", create=True)
    for name in ("dissect", "edit/b", "locate/b", "interpret", "rollout"):  # created out of order
        store.root.create_group(name, attributes={"config": {}, "complete": True})
    assert store.steps() == ["rollout", "interpret", "locate/b", "edit/b", "dissect"]
