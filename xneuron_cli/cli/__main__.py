"""``python -m xneuron_cli.cli``: the ``xneuron`` command."""

from xneuron_cli.cli import main

main()
