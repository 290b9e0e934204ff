"""What the commands print: their tables (rich) and sentences, from the results the library returns."""

from __future__ import annotations

from rich.table import Table

from xneuron_cli.store.records import EditResult


def interpret_table(rows: list[dict], top: int) -> Table:
    """The ``top`` neurons (or other units: ``fL:k``, ...) by Impact Factor, with their Preference Factor and preferred
    attribute."""
    unit = "neuron" if not rows or rows[0]["neuron"][0].isdigit() else "unit"
    t = Table(title=f"top {min(top, len(rows))} of {len(rows)} {unit}s by Impact Factor")
    for col in (unit, "I_n", "P_n", "preferred attribute", "share"):
        t.add_column(col, justify="right" if col != "preferred attribute" else "left")
    for r in rows[:top]:
        t.add_row(r["neuron"], f"{r['impact']:.4g}", f"{r['preference_factor']:.3f}", r["preferred"], f"{r['preferred_share']:+.2f}")
    return t


def locate_table(name: str, result: dict) -> Table:
    """A target's ranked candidates."""
    t = Table(title=f"X-neuron candidates for {name} ({result['n_candidates']} pass I_n > {result['alpha']:.4g}, P_n > {result['beta']})")
    for col in ("rank", "neuron", "distance", "I_n", "P_n"):
        t.add_column(col, justify="right")
    for k, c in enumerate(result["candidates"], 1):
        t.add_row(str(k), c["neuron"], f"{c['distance']:.4f}", f"{c['impact']:.4g}", f"{c['preference_factor']:.3f}")
    return t


def set_sentence(located: dict) -> str:
    """A located set's members with their coefficients, and how well the set fits the target."""
    members = ", ".join(f"{m['neuron']} x {m['coefficient']:.3g}" for m in located["neurons"])
    return f"set edited together (coefficients c_n = e_n / i): {members}; relative residual {located['relative_residual']:.3f}"


def edit_sentence(result: EditResult) -> str:
    """What the edit found, in plain words (:meth:`EditResult.sentence`)."""
    return result.sentence()


def edit_table(result: EditResult) -> Table:
    """Every attribute's change, the unasked ones included: asked, on the tuning episodes, held out, and in the steps
    after the edit (mean, and the largest: a rebound)."""
    after = result.context.get("after", 0)
    t = Table(title="change of each attribute, edited - unedited: mean while the edit is on, and after it")
    for col in ("attribute", "asked", "tuning", "held-out", f"after ({after} steps): mean", "largest"):
        t.add_column(col, justify="left" if col == "attribute" else "right")
    fmt = lambda v: "" if v is None else f"{v:+.4g}"  # noqa: E731
    for r in result.change_rows():
        asked = "" if r["asked"] is None else (fmt(r["asked"]) if r["named"] else "0 (unasked)")
        t.add_row(r["attribute"], asked, fmt(r["tuning"]), fmt(r["heldout"]), fmt(r["after"]), fmt(r["after_peak"]))
    return t


def dissect_table(result: dict) -> Table:
    """Policy Dissection's matched neuron per attribute."""
    kind = "faithful to the original, " if result["faithful"] else ""
    t = Table(title=f"Policy Dissection: nearest neuron per attribute ({kind}STFT window {result['window']})")
    for col in ("attribute", "trace", "neuron", "distance", "sign"):
        t.add_column(col, justify="left" if col in ("attribute", "trace") else "right")
    for r in result["matches"]:
        t.add_row(r["attribute"], r["trace"], r["neuron"], f"{r['distance']:.4f}", f"{r['sign']:+d}")
    return t


def locating_table(summary: dict) -> Table:
    """A suite's locating success rates (held out) per method and behaviour, with intervals and search rounds."""
    table = summary["locating"]
    behaviours = list(next(iter(table.values())))
    t = Table(title=f"{summary['suite']}: locating success rate on held-out episodes, mean [95% interval]")
    t.add_column("method")
    for b in behaviours:
        t.add_column(b, justify="right")
    t.add_column("mean iterations", justify="right")
    for method, row in table.items():
        iterations = sum(row[b]["mean_iterations"] for b in behaviours) / len(behaviours)
        cells = [f"{row[b]['success_rate']:.2f} [{row[b]['interval']['low']:.2f}, {row[b]['interval']['high']:.2f}]" for b in behaviours]
        t.add_row(method, *cells, f"{iterations:.2f}")
    return t
