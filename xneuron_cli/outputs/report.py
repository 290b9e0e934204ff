"""One self-contained HTML report of a run store: summary, sortable neuron table, charts, locate and edit results.

Self-contained so it can be mailed or opened offline: the CSS and the sorting script are inline and every
figure is a base64 PNG data URI. Steps not run yet are said so, not left out silently. Opening the file with
``#sort=<column>`` (``impact``, ``preference_factor``, ... ; ``-desc`` for descending) sorts the table on
load, which is also how the test checks the sorting in a real browser.
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import numpy as np

from xneuron_cli.config import ReportView, default
from xneuron_cli.errors import XNeuronError
from xneuron_cli.method.directions import unit_names
from xneuron_cli.method.interpret import table
from xneuron_cli.method.locate import ranking
from xneuron_cli.outputs.plots import DPI, edit_figure, edit_traces, heatmap, plt, radar, radar_title
from xneuron_cli.store import Store
from xneuron_cli.store.records import (
    DISSECT, EDIT, INTERPRET, INTERVENE, LOCATE, ROLLOUT, EditResult, InterveneInfo, LocateInfo, RolloutInfo, edit_step, locate_step,
)  # fmt: skip

CSS = """
body { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", sans-serif; margin: 0 auto; max-width: 1200px;
       padding: 1.2em 2em 3em; color: #222; background: #fafafa; }
h1 { font-size: 1.6em; margin-bottom: .2em; } h2 { border-bottom: 2px solid #ddd; padding-bottom: .2em; margin-top: 2em; }
table { border-collapse: collapse; background: #fff; margin: .6em 0; }
th, td { padding: .25em .7em; border-bottom: 1px solid #e4e4e4; text-align: right; }
th { background: #eef1f5; position: sticky; top: 0; }
th.sortable { cursor: pointer; user-select: none; } th.sortable:hover { background: #dde3ea; }
th.asc::after { content: " \\25B2"; } th.desc::after { content: " \\25BC"; }
td.name, th.name { text-align: left; } .muted { color: #777; }
.scroll { max-height: 28em; overflow-y: auto; display: inline-block; border: 1px solid #ddd; }
.grid { display: flex; flex-wrap: wrap; gap: .6em; } .grid img { width: 400px; background: #fff; border: 1px solid #ddd; }
img.wide { max-width: 100%; background: #fff; border: 1px solid #ddd; }
.pos { color: #1f5fa8; } .neg { color: #b22222; }
h3.reached { color: #1b7a34; } h3.not_reached { color: #b22222; }
dl.summary { display: grid; grid-template-columns: max-content auto; gap: .2em 1.2em; }
dl.summary dt { font-weight: 600; } dl.summary dd { margin: 0; }
"""

SCRIPT = """
function sortTable(key, descending) {
  const table = document.getElementById("neurons");
  const body = table.tBodies[0];
  const rows = Array.from(body.rows);
  const numeric = table.querySelector(`th[data-key="${key}"]`).dataset.type === "number";
  const field = key.replace(/_([a-z])/g, (_, c) => c.toUpperCase());
  rows.sort((a, b) => {
    const x = a.dataset[field], y = b.dataset[field];
    const order = numeric ? parseFloat(x) - parseFloat(y) : x.localeCompare(y, undefined, {numeric: true});
    return descending ? -order : order;
  });
  rows.forEach(r => body.appendChild(r));
  table.querySelectorAll("th.sortable").forEach(th => {
    th.classList.remove("asc", "desc");
    if (th.dataset.key === key) th.classList.add(descending ? "desc" : "asc");
  });
  table.dataset.sortedBy = key + (descending ? "-desc" : "");
}
document.querySelectorAll("#neurons th.sortable").forEach(th => th.addEventListener("click", () => {
  const again = th.classList.contains("desc");
  sortTable(th.dataset.key, !again);
}));
const wanted = /^#sort=([a-z_]+?)(-desc)?$/.exec(location.hash);
if (wanted) sortTable(wanted[1], Boolean(wanted[2]));
window.addEventListener("load", () => {
  // Figures that failed to decode, for a reader of the DOM (the test) to see: 0 in a good report.
  document.body.dataset.brokenImages = Array.from(document.images).filter(i => !i.naturalWidth).length;
});
"""

#: The neuron table's columns: (data key, header, type, how to show a row's value).
COLUMNS = [
    ("rank", "rank", "number"),
    ("neuron", "neuron", "text"),
    ("impact", "Impact Factor I_n", "number"),
    ("preference_factor", "Preference Factor P_n", "number"),
    ("preferred", "preferred attribute", "text"),
    ("share", "its share P_{n,m}", "number"),
]


def png_uri(fig) -> str:
    """A matplotlib figure as a base64 PNG data URI (the figure is closed)."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI)
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


def _e(value) -> str:
    return html.escape(str(value))


def _img(uri: str, alt: str, cls: str = "") -> str:
    return f'<img src="{uri}" alt="{_e(alt)}"' + (f' class="{cls}"' if cls else "") + ">"


def summary_section(store: Store) -> str:
    """The run: env, policy, sizes, and which steps are done with which settings."""
    info, acts = RolloutInfo.read(store), store.group(ROLLOUT)["activations"]
    items = {
        "store": store.path.resolve(),
        "env": f"{info.env} {info.env_kwargs or ''}",
        "policy": f"{info.policy} ({info.policy_info.get('kind', '?')})",
        "rollout": f"S = {acts.shape[0]} episodes of T = {acts.shape[1]} steps, seed {info.seed}",
        "neurons": f"N = {acts.shape[2]} (layers {' + '.join(map(str, info.layer_sizes))})",
        "attributes": ", ".join(f"{a} ({u})" if u else a for a, u in zip(info.attribute_names, info.attribute_units)),
    }
    if store.has(INTERVENE):
        made = InterveneInfo.read(store)
        items["intervene"] = f"i = {made.magnitude:.4g}, window w = {made.window}, repeats R = {made.repeats}, seed {made.seed}"
    else:
        items["intervene"] = "not run yet (xneuron intervene)"
    rows = "".join(f"<dt>{_e(k)}</dt><dd>{_e(v)}</dd>" for k, v in items.items())
    return f'<h2>Run</h2><dl class="summary">{rows}</dl>'


def neuron_table(rows: list[dict]) -> str:
    """Every neuron, one row each; the headers sort it (numbers by value, names naturally)."""
    head = "".join(
        f'<th class="sortable{" name" if kind == "text" else ""}{" desc" if key == "impact" else ""}" data-key="{key}" '
        f'data-type="{kind}">{_e(label)}</th>'
        for key, label, kind in COLUMNS
    )
    body = []
    for rank, r in enumerate(rows, 1):
        data = {"rank": rank, "neuron": r["neuron"], "impact": r["impact"], "preference_factor": r["preference_factor"],
                "preferred": r["preferred"], "share": r["preferred_share"]}  # fmt: skip
        attrs = " ".join(f'data-{k.replace("_", "-")}="{_e(v)}"' for k, v in data.items())
        sign = "pos" if r["preferred_share"] >= 0 else "neg"
        body.append(
            f"<tr {attrs}><td>{rank}</td><td class=\"name\">{_e(r['neuron'])}</td><td>{r['impact']:.4g}</td>"
            f"<td>{r['preference_factor']:.3f}</td><td class=\"name\">{_e(r['preferred'])}</td>"
            f"<td class=\"{sign}\">{r['preferred_share']:+.2f}</td></tr>"
        )
    return (
        f'<div class="scroll"><table id="neurons" data-sorted-by="impact-desc"><thead><tr>{head}</tr></thead>'
        f"<tbody>{''.join(body)}</tbody></table></div>"
    )


def interpret_section(store: Store, top: int) -> str:
    if not store.has(INTERPRET):
        return "<h2>Neurons</h2><p class=\"muted\">interpret not run yet (xneuron interpret).</p>"
    rows = table(store)
    group, info = store.group(INTERPRET), RolloutInfo.read(store)
    attrs, pref = info.attribute_names, group["preference"][:]
    charts = "".join(
        _img(png_uri(radar(pref[r["index"]], attrs, radar_title(r["neuron"], k, r["impact"], r["preference_factor"]))), f"radar {r['neuron']}")
        for k, r in enumerate(rows[:top], 1)
    )
    heat = heatmap(group["effect"][:], group["impact"][:], unit_names(store), attrs, info.attribute_units)
    return (
        f"<h2>Neurons</h2><p>All {len(rows)} neurons; click a header to sort (again to reverse).</p>{neuron_table(rows)}"
        f"<h2>Preference Vectors of the top {min(top, len(rows))} neurons by Impact Factor</h2><div class=\"grid\">{charts}</div>"
        f"<h2>Effect of every neuron on every attribute</h2>{_img(png_uri(heat), 'heat map of I_nm', 'wide')}"
    )


def locate_section(store: Store) -> str:
    names = store.targets(LOCATE)
    if not names:
        return "<h2>Locate</h2><p class=\"muted\">no target located yet (locate a target first).</p>"
    parts = ["<h2>Locate: X-neuron candidates</h2>"]
    interp, attrs = store.group(INTERPRET), RolloutInfo.read(store).attribute_names
    for name in names:
        if not store.has(locate_step(name)):
            continue
        result, delta = ranking(store, name, 10), LocateInfo.read(store, name).target_delta
        wanted = ", ".join(f"{k} {v:+g}" for k, v in delta.items())
        rows = "".join(
            f"<tr><td>{k}</td><td class=\"name\">{_e(c['neuron'])}</td><td>{c['distance']:.4f}</td>"
            f"<td>{c['impact']:.4g}</td><td>{c['preference_factor']:.3f}</td></tr>"
            for k, c in enumerate(result["candidates"], 1)
        )
        best = result["candidates"][0]
        vector = np.array([delta.get(a, 0.0) for a in attrs])
        fig = radar(interp["preference"][best["index"]], attrs, f"X-neuron {best['neuron']} for {name}\n(purple: the target)",
                    target=vector / np.abs(vector).sum())  # fmt: skip
        parts.append(
            f"<h3>{_e(name)}</h3><p>target: {_e(wanted)}; {result['n_candidates']} candidates pass "
            f"I_n &gt; {result['alpha']:.4g} and P_n &gt; {result['beta']}.</p><div class=\"grid\"><table>"
            "<thead><tr><th>rank</th><th class=\"name\">neuron</th><th>distance</th><th>I_n</th><th>P_n</th></tr></thead>"
            f"<tbody>{rows}</tbody></table>{_img(png_uri(fig), 'X-neuron radar')}</div>"
        )
    return "".join(parts)


def _signed(value) -> str:
    return "" if value is None else f"{value:+.4g}"


def change_table(result: EditResult) -> str:
    """Every attribute's change, the unasked ones included, while the edit is on and after it (the rebound)."""
    after = result.context.get("after", 0)
    rows = "".join(
        f"<tr><td class=\"name\">{_e(r['attribute'])}</td>"
        f"<td>{'' if r['asked'] is None else (_signed(r['asked']) if r['named'] else '0 (unasked)')}</td>"
        f"<td>{_signed(r['tuning'])}</td><td>{_signed(r['heldout'])}</td><td>{_signed(r['after'])}</td><td>{_signed(r['after_peak'])}</td></tr>"
        for r in result.change_rows()
    )
    head = ("<th class=\"name\">attribute</th><th>asked</th><th>tuning episodes</th><th>held-out episodes</th>"
            f"<th>after the edit ({after} steps): mean</th><th>largest</th>")  # fmt: skip
    return f'<table class="changes"><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>'


def edit_section(store: Store) -> str:
    """Each edit: whether it reached its target (status, share, held out, bound, ended episodes), every attribute's
    change, the unasked ones and the steps after the edit included, and its traces."""
    names = [n for n in store.targets(EDIT) if store.has(edit_step(n))]
    if not names:
        return "<h2>Edit</h2><p class=\"muted\">no edit yet (edit a target first).</p>"
    info = RolloutInfo.read(store)
    attrs, units = info.attribute_names, info.attribute_units
    parts = [f"<h2>Edit results</h2><p class=\"muted\">{_e(EditResult.SHARE_MEANING)}.</p>"]
    for name in names:
        traces = edit_traces(store, edit_step(name))
        r = EditResult.from_json(traces["result"])
        est = "given" if r.estimate is None else f"{r.estimate:.4g}"
        status = {"reached": "reached", "not_reached": "not reached", "applied": "applied"}.get(r.status, r.status)
        facts = {
            "status": status, "share (tuning episodes)": "-" if r.share is None else f"{r.share:.0%}",
            "share (held-out episodes)": "-" if r.heldout_share is None else f"{r.heldout_share:.0%} of {r.heldout_episodes}",
            "ended during the edit": f"{r.ended_during_edit} of {r.episodes} tuning"
            + ("" if r.heldout_ended is None else f", {r.heldout_ended} of {r.heldout_episodes} held out"),
            "edit": ", ".join(f"{k} += {v:.4g}" for k, v in r.edits.items()) + (f" (|e| <= {r.bound:.4g})" if r.bound else ""),
            "found": f"estimate ê = {est}, {r.iterations} search rounds, candidate {r.rank} of {len(r.tried)}",
            "window": f"steps {r.start}-{r.start + r.duration - 1}",
        }  # fmt: skip
        rows = "".join(f"<dt>{_e(k)}</dt><dd>{_e(v)}</dd>" for k, v in facts.items())
        parts.append(
            f'<h3 class="edit {_e(r.status)}" data-status="{_e(r.status)}">{_e(name)}: {_e(status)}</h3>'
            f'<p>{_e(r.sentence())}</p><dl class="summary">{rows}</dl>{change_table(r)}'
            f"{_img(png_uri(edit_figure(traces, attrs, units)), f'edit {name}', 'wide')}"
        )
    return "".join(parts)


def dissect_section(store: Store) -> str:
    """Policy Dissection's ranking, where ``xneuron dissect`` ran on the store."""
    if not store.has(DISSECT):
        return ""
    from xneuron_cli.baselines.dissect import matches

    result = matches(store)
    rows = "".join(
        f"<tr><td class=\"name\">{_e(m['attribute'])}</td><td class=\"name\">{_e(m['trace'])}</td><td class=\"name\">{_e(m['neuron'])}</td>"
        f"<td>{m['distance']:.4f}</td><td>{m['sign']:+d}</td></tr>"
        for m in result["matches"]
    )
    kind = "as the original project computes it, " if result["faithful"] else ""
    return (
        f"<h2>Policy Dissection (the baseline)</h2><p>The neuron whose activation spectrum is nearest each attribute's "
        f"({kind}STFT window {result['window']}).</p><table id=\"dissect\"><thead><tr><th class=\"name\">attribute</th>"
        f"<th class=\"name\">trace</th><th class=\"name\">neuron</th><th>distance</th><th>sign</th></tr></thead><tbody>{rows}</tbody></table>"
    )


def provenance(store: Store) -> list[dict]:
    """For each step of the store: its name, the xneuron version that made it, when it finished, and the command."""
    steps = [s for s in (ROLLOUT, INTERVENE, INTERPRET, DISSECT) if s in store.root]
    steps += [f"{kind}/{name}" for kind in (LOCATE, EDIT) for name in store.targets(kind)]
    rows = []
    for step in steps:
        attrs = store.root[step].attrs
        if "version" not in attrs:
            command = "not recorded (made by a version that did not record it)"
        else:
            command = attrs.get("command") or "from Python (no command line)"
        rows.append({"step": step, "version": attrs.get("version", "?"), "finished": attrs.get("finished") or attrs.get("started", "?"),
                     "command": command})  # fmt: skip
    return rows


def provenance_section(store: Store) -> str:
    """How the store was made: for each step, xneuron's version, when it ran and the command that ran it."""
    from xneuron_cli.version import __version__

    rows = "".join(f"<tr><td class=\"name\">{_e(r['step'])}</td><td class=\"name\">{_e(r['version'])}</td>"
                   f"<td class=\"name\">{_e(r['finished'])}</td><td class=\"name\"><code>{_e(r['command'])}</code></td></tr>"
                   for r in provenance(store))  # fmt: skip
    return (
        f"<h2>Provenance</h2><p>Report written by xneuron {_e(__version__)} on {_e(_today())}.</p><table id=\"provenance\"><thead><tr>"
        "<th class=\"name\">step</th><th class=\"name\">xneuron</th><th class=\"name\">finished</th><th class=\"name\">command</th>"
        f"</tr></thead><tbody>{rows}</tbody></table>"
    )


def report_data(store: Store) -> dict:
    """What the report says, for scripts (``report --json``): each edit's verdict and changes, Policy Dissection's
    matches, and each step's provenance."""
    edits = {}
    for name in [n for n in store.targets(EDIT) if store.has(edit_step(n))]:
        r = EditResult.from_json(store.group(edit_step(name)).attrs["result"])
        edits[name] = {"status": r.status, "share": r.share, "heldout_share": r.heldout_share, "heldout_episodes": r.heldout_episodes,
                       "ended_during_edit": r.ended_during_edit, "heldout_ended": r.heldout_ended, "edits": r.edits, "bound": r.bound,
                       "sentence": r.sentence(), "changes": r.change_rows()}  # fmt: skip
    dissected = None
    if store.has(DISSECT):
        from xneuron_cli.baselines.dissect import matches

        dissected = matches(store)
    return {"store": str(store.path.resolve()), "edits": edits, "dissect": dissected, "steps": provenance(store)}


def _today() -> str:
    import datetime as dt

    return dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")


def render(store: Store, top: int = 8) -> str:
    """The whole report as one HTML string."""
    body = (summary_section(store) + interpret_section(store, top) + locate_section(store) + edit_section(store)
            + dissect_section(store) + provenance_section(store))  # fmt: skip
    title = f"xneuron report: {store.path.name}"
    return (
        f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{_e(title)}</title>'
        f'<meta name="viewport" content="width=device-width, initial-scale=1"><style>{CSS}</style></head>'
        f"<body><h1>{_e(title)}</h1>{body}<script>{SCRIPT}</script></body></html>"
    )


def write_report(store: Store, out: str | Path, top: int = default(ReportView, "top")) -> Path:
    """Write the report of ``store`` to ``out``."""
    out = Path(out)
    text = render(store, top)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise XNeuronError(f"cannot write {out}: {exc.strerror or exc}") from None
    return out
