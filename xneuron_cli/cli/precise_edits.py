"""``python -m xneuron_cli.cli.precise_edits PRECISION.yaml --out DIR [--markdown FILE]``: the table of
docs/precise-edits.md (``xneuron_cli.experiments.precision``; ``make precise-edits`` runs it)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    from xneuron_cli.cli import pipeline, tools  # noqa: F401 (registers the commands, whose flags errors name)
    from xneuron_cli.cli.app import flags_of
    from xneuron_cli.errors import XNeuronError
    from xneuron_cli.experiments.precision import HELDOUT_BAND, markdown, run

    parser = argparse.ArgumentParser(prog="python -m xneuron_cli.cli.precise_edits", description=__doc__.splitlines()[0])
    parser.add_argument("precision", type=Path, help="a precision file, e.g. examples/precision.yaml")
    parser.add_argument("--out", type=Path, required=True, help="directory for the run stores")
    parser.add_argument("--markdown", type=Path, help="write the table here (e.g. docs/precise-edits.md)")
    args = parser.parse_args(argv)
    try:
        result = run(args.precision, args.out, os.environ.get("XNEURON_REQUIRE_SHARED") == "1")
    except XNeuronError as exc:
        print(f"error: {flags_of(exc)}", file=sys.stderr)
        return 1
    if args.markdown:
        command = "python -m xneuron_cli.cli.precise_edits " + " ".join(sys.argv[1:] if argv is None else argv)
        args.markdown.write_text(markdown(result, command))
    s = result["summary"]
    print(f"{s['reached']} of {s['pairs']} pairs reached; {s['heldout_in_band']} also held out within {HELDOUT_BAND}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
