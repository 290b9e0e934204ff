"""The ``xneuron`` command line (``xneuron = "xneuron_cli.cli:main"``): the app and its shared options (``app``), the
pipeline's commands (``pipeline``), the other tools (``tools``) and the tables they print (``tables``)."""

from __future__ import annotations

import sys
from typing import Any


def main() -> None:
    """The console entry point. The app is imported here, so that a Ctrl-C while the command is still loading (about a
    second) ends it as quietly as one later: one line, exit 130, nothing written yet."""
    try:
        from xneuron_cli.cli import pipeline, tools  # noqa: F401  (registers the commands on the app, in this order)
        from xneuron_cli.cli.app import main as run
    except KeyboardInterrupt:
        sys.stderr.write("interrupted before the command started; nothing was written\n")
        sys.exit(130)
    run()


def __getattr__(name: str) -> Any:
    if name == "app":  # the Typer app, with every command registered
        from xneuron_cli.cli import pipeline, tools  # noqa: F401
        from xneuron_cli.cli.app import app

        return app
    raise AttributeError(f"module 'xneuron_cli.cli' has no attribute {name!r}")
