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

from xneuron_cli.errors import XNeuronError
from xneuron_cli.method.interpret import table
from xneuron_cli.method.locate import ranking
from xneuron_cli.outputs.plots import DPI, edit_figure, edit_traces, heatmap, plt, radar, radar_title
from xneuron_cli.store import Store
from xneuron_cli.store.records import (
    EDIT, INTERPRET, INTERVENE, LOCATE, ROLLOUT, InterveneInfo, LocateInfo, RolloutInfo, edit_step, locate_step,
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
    heat = heatmap(group["effect"][:], group["impact"][:], info.neuron_names, attrs, info.attribute_units)
    return (
        f"<h2>Neurons</h2><p>All {len(rows)} neurons; click a header to sort (again to reverse).</p>{neuron_table(rows)}"
        f"<h2>Preference Vectors of the top {min(top, len(rows))} neurons by Impact Factor</h2><div class=\"grid\">{charts}</div>"
        f"<h2>Effect of every neuron on every attribute</h2>{_img(png_uri(heat), 'heat map of I_nm', 'wide')}"
    )


def locate_section(store: Store) -> str:
    names = store.targets(LOCATE)
    if not names:
        return "<h2>Locate</h2><p class=\"muted\">no target located yet (xneuron locate --target FILE).</p>"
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


def edit_section(store: Store) -> str:
    names = [n for n in store.targets(EDIT) if store.has(edit_step(n))]
    if not names:
        return "<h2>Edit</h2><p class=\"muted\">no edit yet (xneuron edit --target FILE).</p>"
    info = RolloutInfo.read(store)
    attrs, units = info.attribute_names, info.attribute_units
    parts = ["<h2>Edit results</h2>"]
    for name in names:
        traces = edit_traces(store, edit_step(name))
        r = traces["result"]
        est = "given" if r["estimate"] is None else f"{r['estimate']:.4g}"
        rows = "".join(
            f"<tr><td class=\"name\">{_e(a)}</td><td>{'' if not r['target_change'] else format(r['target_change'][a], '+.4g')}</td>"
            f"<td>{r['achieved_change'][a]:+.4g}</td></tr>"
            for a in attrs
        )
        parts.append(
            f"<h3>{_e(name)}</h3><p>neuron {_e(r['neuron'])}: estimate ê = {est}, edit value e* = {r['value']:.4g} after "
            f"{r['iterations']} iterations; on steps {r['start']}-{r['start'] + r['duration'] - 1} of {r['episodes']} episodes "
            f"({r['ended_during_edit']} ended during the edit).</p>"
            "<table><thead><tr><th class=\"name\">attribute</th><th>target</th><th>achieved (edited - unedited)</th></tr></thead>"
            f"<tbody>{rows}</tbody></table>{_img(png_uri(edit_figure(traces, attrs, units)), f'edit {name}', 'wide')}"
        )
    return "".join(parts)


def render(store: Store, top: int = 8) -> str:
    """The whole report as one HTML string."""
    body = summary_section(store) + interpret_section(store, top) + locate_section(store) + edit_section(store)
    title = f"xneuron report: {store.path.name}"
    return (
        f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{_e(title)}</title>'
        f'<meta name="viewport" content="width=device-width, initial-scale=1"><style>{CSS}</style></head>'
        f"<body><h1>{_e(title)}</h1>{body}<script>{SCRIPT}</script></body></html>"
    )


def write_report(store: Store, out: str | Path, top: int = 8) -> Path:
    """Write the report of ``store`` to ``out``."""
    out = Path(out)
    text = render(store, top)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise XNeuronError(f"cannot write {out}: {exc.strerror or exc}") from None
    return out
