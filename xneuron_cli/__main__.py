"""``python -m xneuron_cli``: the ``xneuron`` command."""

from xneuron_cli.cli import main

main()
