"""The one exception type users see: a one-line message saying what is wrong and what to do."""


class XNeuronError(Exception):
    """A user-facing error. The CLI prints its message on one line and exits non-zero."""
