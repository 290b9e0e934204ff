"""Step 4, ``locate``: the X-neuron whose preference best matches a desired change of attributes.

Candidates are {n : I_n > alpha, P_n > beta} (Eq. 5); among them the X-neuron minimises
sum_m (P_{n,m} - t_m)^2 with t = delta_target / sum_j |delta_target_j|. Attributes the target does not
name want no change.
"""

from __future__ import annotations

import numpy as np

from xneuron_cli.config import LocateConfig, Target, as_target
from xneuron_cli.errors import XNeuronError, setting
from xneuron_cli.method.directions import unit_names, units_of
from xneuron_cli.method.effects import distances, eq5_alpha, rank, signed_distances, target_vector
from xneuron_cli.method.interpret import interpret, note_screened, scale_of
from xneuron_cli.method.twins import alternate, twins_and_image
from xneuron_cli.sim.units import Runtime, upstream_runtime
from xneuron_cli.store import Store, to_jsonable
from xneuron_cli.store.records import INTERPRET, LOCATE, LocatedSet, LocateInfo, Ranking, RolloutInfo, locate_step
from xneuron_cli.store.steps import Step, ensure_upstream, run_step


#: Candidates (nearest single-neuron matches first) searched for a multi-neuron set.
SET_POOL = 64


def small_nnls(rows: np.ndarray, target: np.ndarray, signed: bool) -> tuple[np.ndarray, float]:
    """``coef`` minimising ||coef @ rows - target|| with coef >= 0 (any sign if ``signed``).

    Exact for the few rows a set has (at most 4): every support is solved by least squares and the
    best feasible one kept.
    """
    k = len(rows)
    best, best_residual = np.zeros(k), float(np.linalg.norm(target))
    for mask in range(1, 2**k):
        support = [j for j in range(k) if mask >> j & 1]
        x, *_ = np.linalg.lstsq(rows[support].T, target, rcond=None)
        if not signed and (x < 0).any():
            continue
        residual = float(np.linalg.norm(x @ rows[support] - target))
        if residual < best_residual - 1e-15:
            best, best_residual = np.zeros(k), residual
            best[support] = x
    return best, best_residual


def select_set(effect: np.ndarray, pool: np.ndarray, target: np.ndarray, k: int, signed: bool) -> tuple[list[int], np.ndarray, float]:
    """Greedy forward selection of up to ``k`` neurons whose combined effect best fits ``target``.

    Under the linear response an edit e_n held on every step moves the attributes by about
    (e_n / i) I_{n,.}, so ``target ~ sum_n c_n I_{n,.}`` with c_n = e_n / i; each step adds the neuron
    that lowers the (non-negative) least-squares residual most, and stops when none does.
    """
    chosen: list[int] = []
    coef, residual = np.zeros(0), float(np.linalg.norm(target))
    for _ in range(k):
        trials = []
        for n in pool:
            if n in chosen:
                continue
            c, r = small_nnls(effect[[*chosen, n]], target, signed)
            if c[-1] != 0:
                trials.append((r, int(n), c))
        if not trials:
            break
        r, n, c = min(trials, key=lambda t: (t[0], t[1]))
        if chosen and r >= residual - 1e-12:
            break
        chosen, coef, residual = [*chosen, n], c, r
    return chosen, coef, residual


def locate(store: Store, target: Target | str, config: LocateConfig | None = None, runtime: Runtime | None = None) -> Ranking:
    """Rank the X-neuron candidates for ``target`` (a Target, a target file or a bundled target's name) into
    ``store/locate/<name>``; return the top ``config.top`` (a :class:`Ranking`, ``ran`` set).

    The whole ranking is stored, so ``top`` only decides how much of it is returned. ``signed`` also matches each
    neuron's preference against the negated target (the neuron is then edited negatively). ``neurons`` > 1 also
    finds the set of up to that many neurons whose combined effect fits the target. Where the store has no
    ``interpret`` (or ``intervene``), they are run first with their defaults.
    """
    config, target = config or LocateConfig(), as_target(target)
    ensure_upstream(store, LOCATE, lambda: interpret(store, upstream_runtime(runtime)))
    if config.twins and units_of(store) != "neurons":
        raise XNeuronError(f"twins are neurons' ({setting('twins')}); this store intervened on {units_of(store)}")
    if config.neurons > 1 and units_of(store) != "neurons":
        raise XNeuronError(f"sets of units ({setting('neurons')} > 1) are for neurons only; this store intervened on {units_of(store)}")
    interp, info = store.group(INTERPRET), RolloutInfo.read(store)
    vector = target_vector(target, info.attribute_names, info.env)
    _warn_unmoved(target, info.attribute_names, interp["effect"][:])
    step = locate_step(target.name)
    compute = lambda group, status: _rank_into(store, step, group, target, vector / scale_of(store), config)  # noqa: E731
    key = {**config.stored(target), "interpret": interp.attrs["config"]}
    ran = run_step(store, Step(step, key, compute), (runtime or Runtime()).force)
    note_screened(store)
    return ranking(store, target.name, config.top).as_ran(ran)


def _warn_unmoved(target: Target, names: list[str], effect: np.ndarray) -> None:
    """Warn (one line) of an attribute the target asks to change that no neuron moved at all in this store (yaw on a
    planar walker, say): the ranking then ignores it, and no edit can give it."""
    import warnings

    still = [a for a, v in target.delta.items() if v != 0 and a in names and not np.any(effect[:, names.index(a)])]
    if still:
        warnings.warn(f"{target.name} asks to change {', '.join(still)}, which no neuron changed at all in this store; "
                      "the ranking can only match the other attributes", RuntimeWarning, stacklevel=3)  # fmt: skip


def _rank_into(store: Store, step: str, group, target: Target, vector: np.ndarray, config: LocateConfig) -> dict:
    """Fill ``group`` with the ranking; returns what ``locate/<target>`` records. ``vector`` is the target in the units
    interpret used (raw, or rollout std)."""
    interp = store.group(INTERPRET)
    imp, pf, pref = interp["impact"][:], interp["preference_factor"][:], interp["preference"][:]
    alpha, beta = eq5_alpha(imp, config.alpha), config.beta
    ranked, dist, sign = _ranked(imp, pf, pref, vector, alpha, beta, config.signed)
    if config.twins and ranked.size:
        ranked, sign = _with_twins(store, target, config, ranked, sign, (imp, pf, pref, alpha, beta))
    if ranked.size == 0:
        store.remove(step)
        raise XNeuronError(
            f"no neuron has I_n > {alpha:.4g} and P_n > {beta}; lower {setting('alpha')} or {setting('beta')} "
            f"(the largest I_n is {imp.max():.4g}, the largest P_n {pf.max():.3g})"
        )
    store.array(group, "ranking", ranked.shape, ranked.shape, "int64", -1)[...] = ranked
    store.array(group, "distance", dist.shape, dist.shape, "float64", np.nan)[...] = dist
    store.array(group, "sign", sign.shape, sign.shape, "int8", 1)[...] = sign
    chosen = None
    if config.neurons > 1:
        index, coef, residual = select_set(interp["effect"][:], ranked[:SET_POOL], vector, config.neurons, config.signed)
        chosen = LocatedSet(index, coef.tolist(), residual / float(np.linalg.norm(vector)))
    return LocateInfo({}, alpha, beta, int(ranked.size), dict(target.delta), config.signed, chosen).attrs()


def _ranked(imp: np.ndarray, pf: np.ndarray, pref: np.ndarray, vector: np.ndarray, alpha: float, beta: float,
            signed: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Eq. 5's ranking for ``vector``, each neuron's distance to it and the sign it is edited with (``signed``: the
    nearer of the target and its negation)."""
    dist, sign = signed_distances(pref, vector) if signed else (distances(pref, vector), np.ones(len(pref), np.int8))
    return rank(imp, pf, dist, alpha, beta), dist, sign


def _with_twins(store: Store, target: Target, config: LocateConfig, ranked: np.ndarray, sign: np.ndarray, stats: tuple) -> tuple[np.ndarray, np.ndarray]:
    """The ranking alternating with the twins of the neurons ranked for the target's mirror image (``twins``), and
    the sign each is edited with (a twin's: its partner's)."""
    imp, pf, pref, alpha, beta = stats
    twin, image = twins_and_image(store, target)
    info = RolloutInfo.read(store)
    vector = target_vector(image, info.attribute_names, info.env) / scale_of(store)
    mirrored, _, image_sign = _ranked(imp, pf, pref, vector, alpha, beta, config.signed)
    picks = alternate([(int(n), int(sign[n])) for n in ranked], [(int(twin[n]), int(image_sign[n])) for n in mirrored])
    out = sign.copy()
    for n, s in picks:
        out[n] = s
    return np.array([n for n, _ in picks], np.int64), out


def ranking(store: Store, name: str, top: int) -> Ranking:
    """The stored ranking for target ``name``, best first, as ``locate --json`` prints it."""
    located, interp = LocateInfo.read(store, name), store.group(INTERPRET)
    group = store.group(locate_step(name))
    names = unit_names(store)
    ranked, dist = group["ranking"][:top], group["distance"][:]
    imp, pf = interp["impact"][:], interp["preference_factor"][:]
    sign = group["sign"][:]
    candidates = [
        {"neuron": names[n], "index": int(n), "distance": dist[n], "impact": imp[n], "preference_factor": pf[n]}
        | ({"sign": int(sign[n])} if located.signed else {})
        for n in ranked
    ]
    chosen = {"neurons": located.set.members(names), "relative_residual": located.set.residual} if located.set else None
    return Ranking(name, float(located.alpha), float(located.beta), int(located.n_candidates), to_jsonable(candidates), to_jsonable(chosen))
