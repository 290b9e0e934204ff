"""Step 3, ``interpret``: Impact Factor, Preference Vector and Preference Factor of every neuron (Eqs. 1-4)."""

from __future__ import annotations

import numpy as np

from xneuron_cli.method.intervene import intervene
from xneuron_cli.sim.units import Runtime, upstream_runtime
from xneuron_cli.store import Store
from xneuron_cli.store.records import INTERPRET, INTERVENE, ROLLOUT, InterpretInfo, InterveneInfo, RolloutInfo
from xneuron_cli.store.steps import Step, ensure_upstream, new_or_cached, run_step


def effect(delta: np.ndarray) -> np.ndarray:
    """Eq. 1: I_{n,m}, the mean over episodes and repeats of the window sums ``delta (S, R, N, M)``.

    Episodes too short for the window are NaN and left out.
    """
    flat = delta.reshape(-1, *delta.shape[2:])
    return flat[~np.isnan(flat).any(axis=(1, 2))].mean(axis=0)


def impact(effect_nm: np.ndarray) -> np.ndarray:
    """Eq. 2: I_n = sqrt(sum_m I_{n,m}^2)."""
    return np.sqrt((effect_nm**2).sum(axis=1))


def preference(effect_nm: np.ndarray) -> np.ndarray:
    """Eq. 3: P_{n,m} = I_{n,m} / sum_j |I_{n,j}|; a neuron with no effect at all has P_n = 0."""
    total = np.abs(effect_nm).sum(axis=1, keepdims=True)
    return np.divide(effect_nm, total, out=np.zeros_like(effect_nm), where=total > 0)


def preference_factor(pref: np.ndarray) -> np.ndarray:
    """Eq. 4: P_n = 1 + (1 / log M) sum_m |P_{n,m}| log |P_{n,m}|, with 0 log 0 = 0.

    1 when one attribute takes all the effect, 0 when all M share it equally. A neuron with no effect at
    all gets 0 (Eq. 4 alone would give it 1, the most selective score, which would be a lie).
    """
    m = pref.shape[1]
    a = np.abs(pref)
    plogp = np.where(a > 0, a * np.log(np.where(a > 0, a, 1.0)), 0.0).sum(axis=1)
    factor = 1.0 + plogp / np.log(m) if m > 1 else np.ones(len(pref))
    return np.where(a.sum(axis=1) > 0, factor, 0.0)


def attribute_scale(attributes: np.ndarray, how: str) -> np.ndarray:
    """Per-attribute units for Eq. 1: 1 (raw), or the rollout's standard deviation (``std``).

    An attribute that never varied in the rollout keeps unit 1 rather than dividing by zero.
    """
    m = attributes.shape[-1]
    if how == "none":
        return np.ones(m)
    std = np.nanstd(attributes.reshape(-1, m), axis=0)
    return np.where(std > 0, std, 1.0)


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
        e = effect(source["delta"][:] / scale)
        p = preference(e)
        arrays = {"effect": e, "impact": impact(e), "preference": p, "preference_factor": preference_factor(p), "scale": scale}
        for name, values in arrays.items():
            store.array(group, name, values.shape, values.shape, "float64", np.nan)[...] = values

    ran = new_or_cached(run_step(store, Step(INTERPRET, {"intervene": made.config}, compute), (runtime or Runtime()).force))
    return InterpretInfo.read(store).as_ran(ran)


def table(store: Store) -> list[dict]:
    """One row per neuron, most impactful first: name, index, I_n, P_n and its preferred attribute."""
    group, info = store.group(INTERPRET), RolloutInfo.read(store)
    names, attrs = info.neuron_names, info.attribute_names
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
