"""The one exception type users see: a one-line message saying what is wrong and what to do."""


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
