"""``python -m xneuron_cli.cli.measure --measure FILE --env ENV [--note TEXT]``: measure a policy file over 10 seeds
and record it in the ``.json`` beside it (``xneuron_cli.training.locomotion.measure``), e.g. a checkpoint taken
while its training still runs."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    from xneuron_cli.training.locomotion import measure

    parser = argparse.ArgumentParser(prog="python -m xneuron_cli.cli.measure", description=measure.__doc__.splitlines()[0])
    parser.add_argument("--measure", type=Path, required=True, help="policy .zip to measure")
    parser.add_argument("--env", required=True, help="e.g. gym:Ant-v5")
    parser.add_argument("--note", default="", help="recorded in the report, e.g. which run and step it is from")
    args = parser.parse_args(argv)
    print(json.dumps(measure(args.measure, args.env, note=args.note)["evaluation"], indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
