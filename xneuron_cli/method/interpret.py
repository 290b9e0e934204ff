"""Step 3, ``interpret``: Impact Factor, Preference Vector and Preference Factor of every neuron (Eqs. 1-4, in
``method/effects.py``), into the store."""

from __future__ import annotations

import numpy as np

from xneuron_cli.method.directions import unit_names
from xneuron_cli.method.effects import attribute_scale, effect, impact, preference, preference_factor
from xneuron_cli.method.intervene import intervene
from xneuron_cli.sim.units import Runtime, upstream_runtime
from xneuron_cli.store import Store
from xneuron_cli.store.records import INTERPRET, INTERVENE, ROLLOUT, InterpretInfo, InterveneInfo, RolloutInfo
from xneuron_cli.store.steps import Step, ensure_upstream, new_or_cached, run_step


def scale_of(store: Store) -> np.ndarray:
    """The attribute units interpret used (stores made before ``--normalize`` existed are raw: ones)."""
    group = store.group(INTERPRET)
    return store.read(INTERPRET, "scale") if "scale" in group else np.ones(len(RolloutInfo.read(store).attribute_names))


def interpret(store: Store, runtime: Runtime | None = None) -> InterpretInfo:
    """Fill ``store/interpret`` from ``store/intervene`` (its config is the intervention's). Returns its record (``ran``:
    ``"cached"`` or ``"new"``; the arrays, labelled: ``store.dataset("interpret")``); runs ``intervene`` with its
    defaults first where the store has none."""
    ensure_upstream(store, INTERPRET, lambda: intervene(store, None, upstream_runtime(runtime)))
    source = store.group(INTERVENE)
    made = InterveneInfo.of(source)

    def compute(group, status: str) -> None:
        scale = attribute_scale(store.group(ROLLOUT)["attributes"][:], made.normalize)
        delta = source["delta"][:]
        if made.branched is None:
            e = effect(delta / scale)
        else:  # a screened intervention: only the branched neurons have a measured effect; the others none (0)
            e = np.zeros(delta.shape[2:])
            e[made.branched] = effect(delta[:, :, made.branched] / scale)
        p = preference(e)
        arrays = {"effect": e, "impact": impact(e), "preference": p, "preference_factor": preference_factor(p), "scale": scale}
        for name, values in arrays.items():
            store.array(group, name, values.shape, values.shape, "float64", np.nan)[...] = values

    ran = new_or_cached(run_step(store, Step(INTERPRET, {"intervene": made.config}, compute), (runtime or Runtime()).force))
    note_screened(store)
    return InterpretInfo.read(store).as_ran(ran)


def note_screened(store: Store) -> None:
    """A note, where the intervention was screened, of how many neurons have a measured effect (the rest cannot be
    located or ranked: their effect is 0 by default, not by measurement)."""
    made = InterveneInfo.read(store) if INTERVENE in store.root else None
    if made is not None and made.branched is not None:
        n, quality = len(RolloutInfo.read(store).neuron_names), made.screen_quality or {}
        note = (f"the intervention was screened: {len(made.branched)} of {n} neurons were branched ({len(made.screen_kept)} "
                f"kept by the screen and {len(made.screen_checked or [])} at random); the other {n - len(made.branched)} "
                f"have no measured effect (screen's rank correlation {quality.get('spearman', float('nan')):.2f}, "
                f"top-{quality.get('top', 10)} recall about {quality.get('top_recall', float('nan')):.2f})")  # fmt: skip
        if note not in store.notes:
            store.notes.append(note)


def table(store: Store) -> list[dict]:
    """One row per unit (neuron or feature), most impactful first: name, index, I_n, P_n and its preferred attribute."""
    group, info = store.group(INTERPRET), RolloutInfo.read(store)
    names, attrs = unit_names(store), info.attribute_names
    imp, pf, pref = group["impact"][:], group["preference_factor"][:], group["preference"][:]
    rows = []
    for n in np.argsort(-imp, kind="stable"):
        top = int(np.argmax(np.abs(pref[n])))
        rows.append(
            {
                "neuron": names[n],
                "index": int(n),
                "impact": float(imp[n]),
                "preference_factor": float(pf[n]),
                "preferred": attrs[top],
                "preferred_share": float(pref[n, top]),
                "preference": {a: float(v) for a, v in zip(attrs, pref[n])},
            }
        )
    return rows
