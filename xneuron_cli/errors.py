"""The one exception type users see: a one-line message saying what is wrong and what to do.

The library speaks in its own words: a message names config fields (``setting("window", 10)``) and steps to run
(``step_call("locate", store=path)``), never command-line flags. Read as ``str(exc)`` (a notebook) they show as
``window=10`` and ``locate(Store('x.zarr'))``; the CLI shows the same message with its flags, ``--window 10`` and
``xneuron locate --store x.zarr`` (:func:`render` with ``flags``), so each message is written once.
"""

from __future__ import annotations

import re
from collections.abc import Callable

# A field or a step call, marked inside a message by private-use characters: (field|step, name, value or args).
_OPEN, _SEP, _CLOSE = "\ue000", "\ue001", "\ue002"
_MARK = re.compile(f"{_OPEN}(field|step){_SEP}([^{_SEP}{_CLOSE}]*){_SEP}([^{_CLOSE}]*){_CLOSE}")
_ARG = "\ue003"  # between a step call's arguments, and between each one's name and value
_NO_VALUE = "\ue004"


def setting(name: str, value: object = _NO_VALUE, python: str | None = None) -> str:
    """A config field (``window``), or a field set to a value (``force=True``), named in a message; ``python``:
    what the library says instead, where Python has another way (``a trusting() block``)."""
    shown = _NO_VALUE if value is _NO_VALUE else (repr(value) if isinstance(value, bool) else str(value))
    if python is not None:
        shown = f"{shown}{_ARG}{python}"
    return f"{_OPEN}field{_SEP}{name}{_SEP}{shown}{_CLOSE}"


def step_call(step: str, **args: object) -> str:
    """A step to run, with the arguments that matter (``...`` for the rest): ``step_call("locate", store=path)``."""
    joined = _ARG.join(f"{k}{_ARG}{v}" for k, v in args.items())
    return f"{_OPEN}step{_SEP}{step}{_SEP}{joined}{_CLOSE}"


def flag_name(name: str) -> str:
    """A config field's command-line flag: ``env_kwargs`` -> ``--env-kwargs``."""
    return "--" + name.replace("_", "-")


def render(message: str, flags: bool = False, flag_of: Callable[[str], str] = flag_name) -> str:
    """``message`` with its fields and step calls in the library's words, or (``flags``) the command line's."""

    def one(match: re.Match) -> str:
        kind, name, rest = match.groups()
        if kind == "field":
            rest, _, python = rest.partition(_ARG)
            if python and not flags:
                return python
            if not flags:
                return name if rest == _NO_VALUE else f"{name}={rest}"
            if rest in (_NO_VALUE, "True"):
                return flag_of(name)
            return f"{flag_of(name)} {rest}"
        items = rest.split(_ARG) if rest else []
        args = list(zip(items[::2], items[1::2]))
        if flags:
            return " ".join(["xneuron", name, *("..." if v == "..." else flag_of(k) if v == "True" else f"{flag_of(k)} {v}" for k, v in args)])
        shown = ", ".join("..." if v == "..." else f"Store({v!r})" if k == "store" else f"{k}={v}" if v in ("True", "False")
                          else f"{k}={v!r}" for k, v in args)  # fmt: skip
        return f"{name}({shown})"

    return _MARK.sub(one, message)


class XNeuronError(Exception):
    """A user-facing error. The CLI prints its message on one line, in flags (``cli.app.flags_of``), and exits non-zero."""

    def __str__(self) -> str:
        return render(super().__str__())


class StaleStepError(XNeuronError):
    """A step is stored with another config than the one asked for: ``step``, its store's ``path`` and ``diff``."""

    def __init__(self, step: str, path: object, diff: str) -> None:
        self.step, self.path, self.diff = step, path, diff
        super().__init__(
            f"{step} in {path} was made with another config ({diff}); "
            f"pass {setting('force', True)} to replace it and the steps after it, or use another {setting('store')}"
        )

    def __reduce__(self) -> tuple:
        """Rebuilt from its parts: a worker process (``evaluate --jobs``, a Dask worker) sends it to its parent."""
        return type(self), (self.step, self.path, self.diff)


class Interrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM, in the command) stopped a step: what it wrote is kept, and running it again resumes.

    ``step`` names it; ``done`` of its ``total`` work units (``units``: "episodes", "episode-moments") are complete.
    ``latest`` is the last one raised in this process: the command reads it after click has turned it into an exit
    code."""

    latest: Interrupted | None = None

    def __init__(self, step: str, done: int, total: int, units: str) -> None:
        self.step, self.done, self.total, self.units = step, done, total, units
        Interrupted.latest = self
        super().__init__(f"{step}: {done} of {total} {units} done and kept; run it again to resume")

    def __reduce__(self) -> tuple:
        return type(self), (self.step, self.done, self.total, self.units)
