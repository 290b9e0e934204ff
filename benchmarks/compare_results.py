"""Two regenerations of docs/results.md side by side: the cells of one row and the differences of its contrasts,
per MuJoCo suite, as docs/results-notes.md shows them ("Another CPU's draw").

    python benchmarks/compare_results.py RUN_A/docs/results.md RUN_B/docs/results.md [--row "X-neuron w=1"]

Each run is ``make reproduce`` (its ``xneuron evaluate`` command) into its own clone; the second under
``MKL_CBWR=COMPATIBLE``, another rounding of torch's kernels on the same machine. A contrast's verdict is "above"
(its interval above 0), "below" or "-" (the interval includes 0); "both" marks a verdict the two runs share.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

SUITES = ("ant-forward", "ant-bodyframe", "ant-mirror", "pd-sac-ant")
CELL = re.compile(r"([-+]?\d\.\d\d) \[([-+]?\d\.\d\d), ([-+]?\d\.\d\d)\]")


def section(text: str, suite: str) -> list[str]:
    start = text.index(f"## {suite}: locating")
    end = text.find("\n## ", start + 1)
    return text[start : end if end > 0 else None].splitlines()


def table_rows(lines: list[str], first: str) -> tuple[list[str], dict[str, list[str]]]:
    """The header's behaviours and each row's cells of the first table whose header starts with ``| first |``."""
    head = next(k for k, line in enumerate(lines) if line.startswith(f"| {first} |"))
    names = [c.strip() for c in lines[head].strip("|").split("|")[1:]]
    rows = {}
    for line in lines[head + 2 :]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[cells[0]] = cells[1:]
    return names, rows


def verdict(cell: str) -> str:
    found = CELL.search(cell)
    if not found:
        return "?"
    low, high = float(found.group(2)), float(found.group(3))
    return "above" if low > 0 else "below" if high < 0 else "-"


def compare(a: str, b: str, row: str, against: list[str]) -> str:
    out = []
    for suite in (s for s in SUITES if f"## {s}: locating" in a and f"## {s}: locating" in b):
        la, lb = section(a, suite), section(b, suite)
        names, cells_a = table_rows(la, "method")
        _, cells_b = table_rows(lb, "method")
        _, diff_a = table_rows(la, "difference")
        _, diff_b = table_rows(lb, "difference")
        contrasts = [f"{row} − {name}" for name in against if f"{row} − {name}" in diff_a]
        out += [f"**{suite}**", "", "| behaviour | " + row + " (A) | (B) | " +
                " | ".join(f"− {k.split(' − ')[1]} (A) | (B) | both" for k in contrasts) + " |"]
        out.append("| --- " * (3 + 3 * len(contrasts)) + "|")
        for j, name in enumerate(names[: len(cells_a[row]) - 2]):
            parts = [name, CELL.search(cells_a[row][j]).group(0), CELL.search(cells_b[row][j]).group(0)]
            for k in contrasts:
                va, vb = verdict(diff_a[k][j]), verdict(diff_b[k][j])
                parts += [diff_a[k][j], diff_b[k][j], va if va == vb else "differ"]
            out.append("| " + " | ".join(parts) + " |")
        out.append("")
    return "\n".join(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("a", type=Path)
    parser.add_argument("b", type=Path)
    parser.add_argument("--row", default="X-neuron w=1")
    parser.add_argument("--against", default="random,Policy Dissection", help="the contrasts shown, comma-separated")
    args = parser.parse_args()
    print(compare(args.a.read_text(), args.b.read_text(), args.row, args.against.split(",")))


if __name__ == "__main__":
    main()
