"""The one exception type users see: a one-line message saying what is wrong and what to do."""

from __future__ import annotations


class XNeuronError(Exception):
    """A user-facing error. The CLI prints its message on one line and exits non-zero."""


class StaleStepError(XNeuronError):
    """A step is stored with another config than the one asked for: ``step``, its store's ``path`` and ``diff``."""

    def __init__(self, step: str, path: object, diff: str) -> None:
        self.step, self.path, self.diff = step, path, diff
        super().__init__(
            f"{step} in {path} was made with another config ({diff}); "
            "pass --force to replace it and the steps after it, or use another --store"
        )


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
