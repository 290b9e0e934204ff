"""Figures of a run store: Preference Vector radar charts, the I_{n,m} heat map, and edit traces (Fig. 1, Fig. 4).

Everything draws with matplotlib's Agg backend into PNG files, so it works headless. The functions read a
store and write files; ``xneuron interpret --plot`` and ``xneuron edit --plot`` call them, and so does the
HTML report.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from xneuron_cli.config import InterpretView, default
from xneuron_cli.errors import XNeuronError
from xneuron_cli.method.directions import unit_names
from xneuron_cli.store import Store
from xneuron_cli.store.records import INTERPRET, EditResult, RolloutInfo

POSITIVE, NEGATIVE, TARGET = "#1f77b4", "#d62728", "#7b3fa0"
EDITED, BASELINE = "#d62728", "#555555"
DPI = 110


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(path, dpi=DPI)
    except OSError as exc:
        raise XNeuronError(f"cannot write {path}: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
    return path


def _label_size(m: int) -> float:
    """Axis-label font size that keeps M labels apart on a circle or an axis (17 for Ant still fits)."""
    return float(np.clip(13 - 0.3 * m, 7, 11))


def radar(
    preference: np.ndarray, attributes: list[str], title: str, target: np.ndarray | None = None
) -> Figure:
    """One neuron's Preference Vector P_{n,.} as a radar chart: |P_{n,m}| as the radius, its sign as the colour.

    The radius is the magnitude because a polygon cannot cross zero readably; the dot colour (blue +,
    red -) and the value printed beside the three largest spokes keep the sign. ``target`` (a Preference
    Vector of the target, same units) is drawn as a purple outline, as in the paper's Fig. 1.
    """
    m = len(attributes)
    angles = np.linspace(0, 2 * np.pi, m, endpoint=False)
    closed = np.append(angles, angles[0])
    mag = np.abs(preference)
    rmax = max(float(mag.max()), float(np.abs(target).max()) if target is not None else 0.0, 1e-9) * 1.1
    fig = plt.figure(figsize=(6.6, 6.0))
    ax = fig.add_subplot(projection="polar")
    ax.set_theta_offset(np.pi / 2)
    ax.set_theta_direction(-1)
    ax.fill(closed, np.append(mag, mag[0]), color=POSITIVE, alpha=0.18)
    ax.plot(closed, np.append(mag, mag[0]), color=POSITIVE, lw=1.6)
    ax.scatter(angles, mag, c=[POSITIVE if v >= 0 else NEGATIVE for v in preference], s=28, zorder=3)
    if target is not None:
        t = np.abs(target)
        ax.plot(closed, np.append(t, t[0]), color=TARGET, lw=1.4, ls="--", label="target")
        ax.legend(loc="lower right", bbox_to_anchor=(1.15, -0.12), fontsize=8, frameon=False)
    ax.set_ylim(0, rmax)
    ax.set_xticks(angles)
    ax.set_xticklabels([f"{_wrap(a, 14)}\n{_signed(v)}" for a, v in zip(attributes, preference)], fontsize=_label_size(m))
    for label, v, angle in zip(ax.get_xticklabels(), preference, angles):
        label.set_color(POSITIVE if v >= 0.005 else NEGATIVE if v <= -0.005 else "#777777")
        side = np.sin(angle)  # clockwise from the top: > 0 on the right half
        label.set_horizontalalignment("left" if side > 0.2 else "right" if side < -0.2 else "center")
    ax.tick_params(axis="x", pad=4)
    ax.tick_params(axis="y", labelsize=7, colors="#777777")
    ax.set_rlabel_position(180 / max(m, 1))
    fig.suptitle(title, fontsize=10.5)
    fig.text(0.5, 0.015, "radius |P_{n,m}|; blue: the neuron raises the attribute, red: lowers it", ha="center",
             fontsize=7.5, color="#555555")  # fmt: skip
    fig.subplots_adjust(left=0.2, right=0.8, top=0.8, bottom=0.12)
    return fig


def _signed(v: float) -> str:
    return f"{v:+.2f}" if abs(v) >= 0.005 else "0.00"


def _wrap(text: str, width: int) -> str:
    return "\n".join(textwrap.wrap(text, width, break_on_hyphens=False)) or text


def radar_title(neuron: str, rank: int, impact: float, pref_factor: float) -> str:
    return f"#{rank} neuron {neuron}\nImpact Factor I_n = {impact:.4g}   Preference Factor P_n = {pref_factor:.2f}"


def heatmap(effect: np.ndarray, impact: np.ndarray, neurons: list[str], attributes: list[str], units: list[str]) -> Figure:
    """I_{n,m} of every neuron, rows sorted by I_n (largest on top), each column scaled by its largest |I_{n,m}|.

    Attributes come in different units (m/s², rad/s, ...), so one colour scale for all would show only the
    largest-unit column; the per-column scale is printed under each column name instead.
    """
    order = np.argsort(-impact, kind="stable")
    scale = np.abs(effect).max(axis=0)
    scaled = np.divide(effect, scale, out=np.zeros_like(effect), where=scale > 0)[order]
    n, m = scaled.shape
    fig, ax = plt.subplots(figsize=(min(3.0 + 0.62 * m, 14), min(2.4 + 0.14 * n, 16)))
    image = ax.imshow(scaled, aspect="auto", cmap="RdBu_r", vmin=-1, vmax=1, interpolation="nearest")
    ax.set_xticks(range(m))
    ax.set_xticklabels([f"{a}\n±{s:.2g} {u}".rstrip() for a, s, u in zip(attributes, scale, units)],
                       rotation=60, ha="right", rotation_mode="anchor", fontsize=9)  # fmt: skip
    every = max(1, int(np.ceil(n / 40)))
    ticks = np.arange(0, n, every)
    ax.set_yticks(ticks)
    ax.set_yticklabels([f"{neurons[order[t]]}  ({impact[order[t]]:.2g})" for t in ticks], fontsize=7)
    ax.set_ylabel("neuron (I_n), sorted by Impact Factor" + (f", every {every}th labelled" if every > 1 else ""))
    fig.colorbar(image, ax=ax, fraction=0.04, pad=0.02, label="I_{n,m} / max_n |I_{n,m}|")
    ax.set_title(f"Effect I_{{n,m}} of all {n} neurons on {m} attributes", fontsize=11)
    fig.tight_layout()
    return fig


def interpret_plots(store: Store, out_dir: str | Path, top: int = default(InterpretView, "top")) -> list[Path]:
    """Write ``radar_<rank>_<neuron>.png`` for the ``top`` neurons by I_n and ``heatmap.png`` into ``out_dir``."""
    out_dir = Path(out_dir)
    group, info = store.group(INTERPRET), RolloutInfo.read(store)
    neurons, attrs = unit_names(store), info.attribute_names
    imp, pf, pref = group["impact"][:], group["preference_factor"][:], group["preference"][:]
    paths = []
    for rank, n in enumerate(np.argsort(-imp, kind="stable")[:top], 1):
        fig = radar(pref[n], attrs, radar_title(neurons[n], rank, imp[n], pf[n]))
        paths.append(_save(fig, out_dir / f"radar_{rank:02d}_{neurons[n].replace(':', '-')}.png"))
    fig = heatmap(group["effect"][:], imp, neurons, attrs, info.attribute_units)
    paths.append(_save(fig, out_dir / "heatmap.png"))
    return paths


def edit_traces(store: Store, step: str) -> dict:
    """The traces of an edit for plotting: stored context (before, window, after) or, for older stores, the window."""
    group = store.group(step)
    result = EditResult.of(group)
    if "context_edited" in group:
        edited, baseline = group["context_edited"][:], group["context_baseline"][:]
        before = int(result.context["before"])
    else:
        edited, baseline, before = group["trace_edited"][:], group["trace_baseline"][:], 0
    steps = result.start - before + np.arange(edited.shape[1])
    return {"edited": edited, "baseline": baseline, "steps": steps, "result": result}


def edit_figure(traces: dict, attributes: list[str], units: list[str]) -> Figure:
    """Each attribute over time with and without the edit, the edit window shaded (the paper's Fig. 4).

    Lines are the mean over the evaluation episodes; thin lines are the single episodes.
    """
    result, steps = traces["result"], traces["steps"]
    m = len(attributes)
    cols = min(3, m) if m <= 9 else 4
    rows = int(np.ceil(m / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 2.5 * rows + 0.9), squeeze=False, sharex=True)
    lo, hi = result["start"] - 0.5, result["start"] + result["duration"] - 0.5
    for k, ax in enumerate(axes.flat):
        if k >= m:
            ax.set_visible(False)
            continue
        # edited first and thick, unedited over it and thinner: both stay visible where they agree
        for key, color, label, lw in (("edited", EDITED, "edited", 2.2), ("baseline", BASELINE, "unedited", 1.2)):
            data = traces[key][..., k]
            ax.plot(steps, data.T, color=color, lw=0.6, alpha=0.25)
            ax.plot(steps, _nanmean(data), color=color, lw=lw, label=label)
        ax.axvspan(lo, hi, color="#f2c14e", alpha=0.3, lw=0)
        ax.set_title(f"{attributes[k]}" + (f" ({units[k]})" if units[k] else ""), fontsize=9.5)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.25)
    for ax in axes[-1]:
        ax.set_xlabel("step", fontsize=9)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    handles.append(plt.Rectangle((0, 0), 1, 1, color="#f2c14e", alpha=0.3))
    labels.append("edit on")
    fig.legend(handles, labels, loc="upper right", ncol=3, fontsize=9, frameon=False)
    who = result["target"] or "manual edit"
    fig.suptitle(f"{who}: {result.label()} on steps {result['start']}-"
                 f"{result['start'] + result['duration'] - 1}, mean of {_episodes(result['episodes'])}", x=0.02,
                 ha="left", fontsize=11)  # fmt: skip
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.4 / fig.get_figheight()))
    return fig


def _episodes(n: int) -> str:
    return f"{n} episode" + ("" if n == 1 else "s")


def _nanmean(data: np.ndarray) -> np.ndarray:
    """Mean over episodes that ignores episodes already ended (NaN), without numpy's empty-slice warning."""
    count = (~np.isnan(data)).sum(axis=0)
    total = np.nansum(data, axis=0)
    return np.divide(total, count, out=np.full(total.shape, np.nan), where=count > 0)


def edit_plot(store: Store, step: str, path: str | Path) -> Path:
    """Write the edit-trace figure of ``store/<step>`` to ``path`` (PNG)."""
    info = RolloutInfo.read(store)
    fig = edit_figure(edit_traces(store, step), info.attribute_names, info.attribute_units)
    return _save(fig, Path(path))


def locating_plot(methods: list[str], behaviours: list[str], table: dict, path: str | Path) -> Path:
    """Grouped bars: each method's locating success rate per behaviour (``xneuron evaluate``), with its 95%
    interval as an error bar where the cell has one."""
    fig, ax = plt.subplots(figsize=(1.6 + 1.5 * len(behaviours), 3.4 + 0.22 * ((len(methods) + 3) // 4)))
    width = 0.8 / len(methods)
    x = np.arange(len(behaviours))
    for k, method in enumerate(methods):
        # beyond the default cycle's 10 colours, 20 distinct ones (then hatches), so that no two rows share a look
        look = {} if len(methods) <= 10 else {"color": plt.get_cmap("tab20")(k % 20), "hatch": "//" if k >= 20 else None}
        cells = [table[method][b] for b in behaviours]
        rates = [c["success_rate"] for c in cells]
        err = None
        if all("interval" in c for c in cells):
            err = np.array([[max(c["success_rate"] - c["interval"]["low"], 0), max(c["interval"]["high"] - c["success_rate"], 0)] for c in cells]).T
        ax.bar(x + (k - (len(methods) - 1) / 2) * width, rates, width, label=method, yerr=err, capsize=2, error_kw={"elinewidth": 0.8},
               **look)  # fmt: skip
    ax.set_xticks(x, behaviours)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("locating success rate")
    ax.legend(fontsize=7, ncol=min(len(methods), 4), loc="upper center", bbox_to_anchor=(0.5, -0.1), frameon=False)
    fig.tight_layout()
    return _save(fig, Path(path))


def cost_plot(windows: list[tuple[int, str]], behaviours: list[str], table: dict, path: str | Path) -> Path:
    """Mean fine-tuning iterations against the intervention window w, one line per behaviour (Fig. 6)."""
    fig, ax = plt.subplots(figsize=(4.6, 3.2))
    ws = [w for w, _ in windows]
    for b in behaviours:
        ax.plot(ws, [table[name][b]["mean_iterations"] for _, name in windows], marker="o", label=b)
    ax.set_xscale("log", base=2)
    ax.set_xticks(ws, [str(w) for w in ws])
    ax.set_xlabel("intervention window w (steps)")
    ax.set_ylabel("mean search iterations")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, Path(path))


def shared_control_plot(rows: list[dict], path: str | Path) -> Path:
    """Fig. 3: success rate, total cost and commands issued against traffic density, one line per method."""
    methods = list(dict.fromkeys(r["method"] for r in rows))
    panels = (("success_rate", "success rate"), ("total_cost", "total cost"), ("commands", "commands issued"))
    fig, axes = plt.subplots(1, len(panels), figsize=(11, 3.1))
    for ax, (key, label) in zip(axes, panels):
        for method in methods:
            mine = [r for r in rows if r["method"] == method]
            ax.plot([r["density"] for r in mine], [r[key] for r in mine], marker="o", label=method)
        ax.set_xlabel("traffic density")
        ax.set_ylabel(label)
    axes[0].set_ylim(-0.05, 1.05)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, Path(path))


def course_view(checkpoints) -> tuple[np.ndarray, np.ndarray]:
    """The (x, y) lower and upper corners of the course plot's view: the start and the checkpoints, with a margin
    of half the course's larger side (at least 8 m)."""
    corners = np.vstack([[0.0, 0.0], np.asarray(checkpoints, np.float64)])
    margin = max(8.0, 0.5 * float(np.ptp(corners, axis=0).max()))
    return corners.min(axis=0) - margin, corners.max(axis=0) + margin


def course_plot(rows: list[dict], paths: list[np.ndarray], checkpoints, radius: float, path: str | Path) -> Path:
    """Table I from above: every episode's torso path, one panel per method, the checkpoints as circles
    (numbered), each path ending in a cross where the walker fell. The view is the course and a margin around it
    (paths leaving it are cut at its edge): a walker that wanders 100 m away would otherwise shrink the course
    to a dot in every panel."""
    low, high = course_view(checkpoints)
    height = 1.2 + 3.0 * float((high[1] - low[1]) / (high[0] - low[0]))  # the panel's aspect, and room for the titles
    fig, axes = plt.subplots(1, len(rows), figsize=(3.3 * len(rows), height), squeeze=False, sharex=True, sharey=True)
    for ax, row, runs in zip(axes[0], rows, paths):
        for e, xy in enumerate(runs):
            xy = xy[~np.isnan(xy).any(axis=1)]
            ax.plot(xy[:, 0], xy[:, 1], lw=0.9, alpha=0.8)
            if row["per_episode"][e]["fell"]:
                ax.plot(xy[-1, 0], xy[-1, 1], "kx", ms=5)
        for k, (x, y) in enumerate(checkpoints):
            ax.add_patch(plt.Circle((x, y), radius, fill=False, color="crimson", lw=1.2))
            ax.annotate(str(k + 1), (x, y), ha="center", va="center", fontsize=8, color="crimson")
        ax.plot(0, 0, "k^", ms=5)
        ax.set_title(f"{row['method']}\n{row['checkpoints']:.1f}/{row['checkpoints_total']} checkpoints, {row['success_rate']:.0%}", fontsize=8)
        ax.set_xlim(low[0], high[0])
        ax.set_ylim(low[1], high[1])
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("x (m)")
    axes[0][0].set_ylabel("y (m)")
    fig.tight_layout()
    return _save(fig, Path(path))
