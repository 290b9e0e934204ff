"""What the commands print: their tables (rich) and sentences, from the results the library returns."""

from __future__ import annotations

from rich.table import Table

from xneuron_cli.store.records import EditResult


def interpret_table(rows: list[dict], top: int) -> Table:
    """The ``top`` neurons by Impact Factor, with their Preference Factor and preferred attribute."""
    t = Table(title=f"top {min(top, len(rows))} of {len(rows)} neurons by Impact Factor")
    for col in ("neuron", "I_n", "P_n", "preferred attribute", "share"):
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
    """What the edit found, in plain words: reached or not, with which neuron, value and share, and held out."""
    window = f"steps {result['start']}-{result['start'] + result['duration'] - 1}"
    edit_text = f"neuron {result['neuron']} += {result['value']:.4g}" + (f" (|e| <= {result['bound']:.3g})" if result.get("bound") else "")
    if result["status"] == "applied":
        text = f"applied {edit_text} on {window} of {result['episodes']} episodes"
    else:
        shown = f"{result['share']:.0%}" if result.get("share") is not None else "-"
        if result["status"] == "reached":
            text = f"reached the target with {edit_text}: {shown} of the asked change on {window} of {result['episodes']} tuning episodes"
        else:
            text = f"could not reach the target: the best edit, {edit_text}, gives {shown} of the asked change on {window}"
        if result.get("iterations"):
            text += f", after {result['iterations']} search rounds ({result['evaluations']} values)"
        if result.get("rank", 1) > 1 or len(result.get("tried", [])) > 1:
            text += f"; candidate {result['rank']} of {len(result['tried'])} tried"
    if result.get("heldout_share") is not None:
        text += f". On {result['heldout_episodes']} held-out episodes: {result['heldout_share']:.0%}, {result['heldout_ended']} ended"
    return text + "."


def edit_table(result: EditResult) -> Table:
    """The mean change of each attribute while the edit is on: asked, on the tuning episodes and held out."""
    t = Table(title="mean change of attributes while the edit is on (edited - unedited)")
    t.add_column("attribute")
    t.add_column("target", justify="right")
    t.add_column("tuning", justify="right")
    t.add_column("held-out", justify="right")
    for name, achieved in result.achieved_change.items():
        wanted = result.target_change[name] if result.target_change else None
        held_out = (result.heldout_change or {}).get(name)
        t.add_row(name, "" if wanted is None else f"{wanted:+.4g}", f"{achieved:+.4g}", "" if held_out is None else f"{held_out:+.4g}")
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
