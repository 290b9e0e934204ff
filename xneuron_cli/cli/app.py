"""The ``xneuron`` app: its options, progress bars, messages and ``main`` (one-line errors, no tracebacks).

The commands are in ``pipeline`` (the method's steps, ``report``, ``dissect``) and ``tools`` (``evaluate``,
``envs``, ``policies``, ``train``, ``commands``, ``play``); each parses its flags into the step's config model,
calls the library function and prints (its tables in ``tables``). Every step is a plain function of the library
(``xneuron_cli.method.rollout.rollout`` and so on); tests call those directly.
"""

from __future__ import annotations

import functools
import inspect
import json
import os
import signal
import sys
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Annotated, Any, Optional

import typer
from pydantic import BaseModel
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from xneuron_cli.errors import XNeuronError, flag_name, render

app = typer.Typer(
    add_completion=True,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
    help="Interpret, locate and edit the neurons of a trained RL policy (the X-neuron method).",
)


def _version(value: bool) -> None:
    if value:
        from xneuron_cli.version import __version__

        out.print(f"xneuron {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[Optional[bool], typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")] = None,
) -> None:
    """Interpret, locate and edit the neurons of a trained RL policy (the X-neuron method)."""


out = Console()
err = Console(stderr=True)
for _console in (out, err):  # piped or redirected: one line per message, never wrapped at 80 columns (grep-able logs),
    if not _console.is_terminal:  # and tables as wide as they need
        _console.soft_wrap, _console.width = True, 200


def option(model: type[BaseModel], name: str, *decls: str, **kwargs: Any) -> Any:
    """The flag of config field ``name``: its help is the field's description, written once in the model. The
    parameter's default is ``default(model, name)`` (tests/test_layout.py checks both, for every command)."""
    text = model.model_fields[name].description or ""
    return typer.Option(*decls, help=f"{text[:1].upper()}{text[1:]}.", **kwargs)


class Normalize(str, Enum):
    none = "none"
    std = "std"


class Units(str, Enum):
    neurons = "neurons"
    features = "features"
    directions = "directions"


class DirectionKind(str, Enum):
    steering = "steering"
    random = "random"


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
    """Progress of a command's work units on stderr: a rich bar on a terminal; plain lines when piped or redirected
    (``rollout: 3 of 8 episodes, 12 s``), at most one a second and always the last, so a log shows it advance."""

    def __init__(self, progress: Progress | None, description: str, total: int | None, unit: str) -> None:
        self.progress, self.unit, self.name = progress, unit, description.split(" (")[0]
        self.total, self.completed, self.started, self.printed = total, 0, time.monotonic(), -1.0
        self.task = progress.add_task(description, total=total) if progress is not None else None

    def start(self, total: int, already: int = 0) -> None:
        self.total, self.completed = total, already
        if self.progress is not None:
            self.progress.update(self.task, total=total, completed=already)
        if already:
            out.print(f"resuming: {already} of {total} {self.unit} already done")
        self._line(force=True)

    def __call__(self, n: int = 1) -> None:
        self.completed += n
        if self.progress is not None:
            self.progress.advance(self.task, n)
        else:
            self._line(force=self.total is not None and self.completed >= self.total)

    def _line(self, force: bool = False) -> None:
        now = time.monotonic()
        if self.progress is not None or (not force and now - self.printed < 1.0):
            return
        self.printed = now
        of = f" of {self.total}" if self.total is not None else ""
        err.print(f"{self.name}: {self.completed}{of} {self.unit}, {now - self.started:.0f} s", markup=False, highlight=False, soft_wrap=True)


@contextmanager
def bar(description: str, total: int | None = None, unit: str = "units"):
    if not err.is_terminal:
        yield Bar(None, description, total, unit)
        return
    columns = (
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn()
    )  # fmt: skip
    with Progress(*columns, console=err, transient=False) as p:
        yield Bar(p, description, total, unit)


@dataclass(frozen=True)
class ScaleOut:
    """Where a step's work units run: ``--workers`` local processes, or a ``--scheduler`` and its ``--tls-*`` files."""

    workers: int | None = None
    scheduler: str | None = None
    tls: dict[str, str] | None = None

    def runtime(self, env: str, **settings: Any) -> Any:
        """The library's Runtime for a step on ``env`` (its default workers where none are given)."""
        from xneuron_cli.sim.units import Runtime, default_workers

        return Runtime(workers=self.workers or default_workers(env), scheduler=self.scheduler, tls=self.tls, **settings)


_SCALE_OUT_FLAGS = {"workers": WorkersOpt, "scheduler": SchedulerOpt, "tls_ca_file": TlsCaOpt, "tls_cert": TlsCertOpt, "tls_key": TlsKeyOpt}


def scale_out_options(command: Any) -> Any:
    """Give a command the scale-out flags in place of its ``scale_out`` parameter, which receives them as one
    :class:`ScaleOut` (Typer has no parameter groups: the flags are declared once here for every step that runs
    work units)."""
    signature = inspect.signature(command, eval_str=True)
    flags = [inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=None, annotation=kind) for name, kind in _SCALE_OUT_FLAGS.items()]
    params = []
    for p in signature.parameters.values():
        params += flags if p.name == "scale_out" else [p.replace(kind=inspect.Parameter.KEYWORD_ONLY)]

    @functools.wraps(command)
    def with_scale_out(**kwargs: Any) -> Any:
        given = {name: kwargs.pop(name) for name in _SCALE_OUT_FLAGS}
        files = {k: str(given[flag]) for k, flag in (("ca_file", "tls_ca_file"), ("cert", "tls_cert"), ("key", "tls_key")) if given[flag]}
        return command(**kwargs, scale_out=ScaleOut(given["workers"], given["scheduler"], files or None))

    with_scale_out.__signature__ = signature.replace(parameters=params)  # type: ignore[attr-defined]
    with_scale_out.__annotations__ = {p.name: p.annotation for p in params}
    return with_scale_out


def trust(flag: bool) -> None:
    """``--trust-policy-code`` for the rest of this command (one command per process; else the environment
    variable XNEURON_TRUST_POLICY_CODE decides)."""
    if flag:
        from xneuron_cli.policies.trust import _TRUST

        _TRUST.set(True)


def status(step: str, status: str, store: Path) -> None:
    if status == "cached":
        out.print(f"{step}: cache hit, {store} already holds it with this config (use --force to recompute)")
    elif status == "resumed":
        out.print(f"{step}: resumed and completed in {store}")
    else:
        out.print(f"{step}: done, written to {store}")


def open_store(path: Path, create: bool = False):
    from xneuron_cli.store import Store

    return Store(path, create=create)


def notes(store) -> None:
    for note in store.notes:
        out.print(f"note: {note}")


#: Fields whose flag is not their name with dashes: the library's ``names`` of edits, and the TLS files together.
_FLAG_OF = {"names": "--from-edits", "tls": "--tls-*"}


def _flags() -> dict[str, str]:
    """Each option's name -> its flag, over the registered commands (built when an error is printed: no cache that
    a call before the commands are registered could leave wrong)."""
    found: dict[str, str] = {}
    for sub in typer.main.get_command(app).commands.values():
        for param in sub.params:
            if param.opts and param.opts[0].startswith("--"):
                found.setdefault(param.name, param.opts[0])
    return {**found, **_FLAG_OF}


def flag(field: str) -> str:
    """The flag that sets a config field: the commands' own option names (``out_file`` -> ``--out``), else
    ``--`` and the name with dashes."""
    return _flags().get(field) or flag_name(field)


def flags_of(exc: XNeuronError) -> str:
    """A library error as the command line says it: its fields as flags, its steps as ``xneuron`` commands."""
    return render(str(exc.args[0]) if exc.args else "", flags=True, flag_of=flag)


def print_json(value) -> None:
    sys.stdout.write(json.dumps(value, indent=2) + "\n")


def _show_warning(message, category, filename, lineno, file=None, line=None, _default=warnings.showwarning) -> None:
    """xneuron's own warnings (e.g. the slower lockstep path) as one ``note:`` line; others as Python shows them."""
    if "xneuron_cli" in str(filename):
        err.print(f"note: {message}", markup=False, highlight=False, soft_wrap=True)
    else:
        _default(message, category, filename, lineno, file, line)


def _damage_message() -> str:
    """A chunk failed its checksum while a command read it: which step holds it, and how to recompute it."""
    from xneuron_cli.store.zarr_store import Store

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


# click's exception classes, which typer vendors under a private module: found through a public one's bases
_CLICK = {c.__name__: c for c in typer.BadParameter.__mro__}
_UsageError, _ClickException = _CLICK["UsageError"], _CLICK["ClickException"]


#: Set by SIGTERM, which the command takes as it takes Ctrl-C (the exit code tells them apart: 143, not 130).
_TERMINATED: list[bool] = []


def _on_sigterm(signum: int, frame: Any) -> None:
    _TERMINATED.append(True)
    raise KeyboardInterrupt


def _interrupted(cause: BaseException | None) -> None:
    """One line on what an interrupted command kept and how to resume; exit 130 (Ctrl-C) or 143 (SIGTERM)."""
    from xneuron_cli.errors import Interrupted

    cause = cause if isinstance(cause, Interrupted) else Interrupted.latest  # typer keeps only the exit code
    if cause is not None:
        what = f"{cause.step} has {cause.done} of {cause.total} {cause.units} done"
        err.print(f"interrupted: {what}, kept; rerun the same command to resume", markup=False, highlight=False, soft_wrap=True)
    else:
        err.print("interrupted; what was written is kept, rerun the same command to resume", soft_wrap=True)
    sys.exit(143 if _TERMINATED else 130)


def main() -> None:
    """Console entry point: one-line errors, no tracebacks, non-zero exit.

    The command (not the library) sets what a headless machine needs where it is unset: MuJoCo renders with
    OSMesa off-screen (``apt-get install libosmesa6``; MUJOCO_GL=egl or glfw to use another), pygame with
    SDL's dummy driver when there is no display."""
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # no pygame banner on stdout (--json stays parseable)
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    _glfw_without_a_subprocess()
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    warnings.showwarning = _show_warning
    signal.signal(signal.SIGTERM, _on_sigterm)
    import shlex

    from xneuron_cli.store.zarr_store import INVOKED_AS

    os.environ[INVOKED_AS] = shlex.join(["xneuron", *sys.argv[1:]])  # every step it writes records it (the report shows it)
    try:
        code = app(standalone_mode=False)  # usage errors come back here, to be printed on one line
    except _UsageError as exc:
        if type(exc).__name__ == "NoArgsIsHelpError":  # a bare `xneuron`: the help, as click prints it
            exc.show()
            sys.exit(exc.exit_code)
        hint = f" (see `{exc.ctx.command_path} -h`)" if exc.ctx is not None else ""
        err.print(f"error: {exc.format_message().replace('Value error, ', '')}{hint}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(exc.exit_code)
    except typer.Abort as exc:  # click turns a KeyboardInterrupt (Ctrl-C, or SIGTERM here) into Abort
        _interrupted(exc.__cause__)
    except _ClickException as exc:
        err.print(f"error: {exc.format_message()}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt as exc:
        _interrupted(exc)
    except SystemExit as exc:
        if exc.code == 130:  # typer's exit on Ctrl-C, which it leaves silent
            _interrupted(None)
        raise
    except XNeuronError as exc:
        err.print(f"error: {flags_of(exc)}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(1)
    except (ValueError, RuntimeError) as exc:
        from xneuron_cli.store.zarr_store import is_damage

        if not is_damage(exc):
            raise
        err.print(f"error: {_damage_message()}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(1)
    except OSError as exc:
        from xneuron_cli.store.zarr_store import disk_full

        if not disk_full(exc):
            raise
        err.print(
            "error: no space left on the device holding the store; free space or use another --store, "
            "then rerun the same command to resume (what was written is kept)",
            markup=False, highlight=False, soft_wrap=True,
        )  # fmt: skip
        sys.exit(1)
    if code == 130:  # typer's answer to a KeyboardInterrupt (Ctrl-C, or SIGTERM here), which it leaves silent
        _interrupted(None)  # outside the try: its own exit must not reach the SystemExit handler (said twice)
    sys.exit(code if isinstance(code, int) else 0)


def _glfw_without_a_subprocess() -> None:
    """Point ``glfw`` (imported by every gymnasium MuJoCo env) at the library it bundles, unless GLFW renders.

    Unset, its import runs a Python subprocess to read the library's version; a Ctrl-C that lands then breaks that
    child's pipe and it prints a traceback into the command's stderr. Headless (``osmesa``, ``egl``) GLFW is never used."""
    import importlib.util

    if os.environ.get("PYGLFW_LIBRARY") or os.environ.get("MUJOCO_GL") == "glfw":
        return
    spec = importlib.util.find_spec("glfw")  # found, not imported
    if spec is None or not spec.submodule_search_locations:
        return
    bundled = Path(next(iter(spec.submodule_search_locations))) / os.environ.get("PYGLFW_LIBRARY_VARIANT", "x11") / "libglfw.so"
    if bundled.is_file():
        os.environ["PYGLFW_LIBRARY"] = str(bundled)
