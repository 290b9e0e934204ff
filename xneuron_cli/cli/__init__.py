"""The ``xneuron`` command line (``xneuron = "xneuron_cli.cli:main"``): the app and its shared options (``app``), the
pipeline's commands (``pipeline``), the other tools (``tools``) and the tables they print (``tables``)."""

from xneuron_cli.cli.app import app, main  # noqa: F401
from xneuron_cli.cli import pipeline, tools  # noqa: E402,F401  (registers the commands on the app, in this order)
