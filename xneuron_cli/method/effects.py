"""Eqs. 1-5 of the paper as plain functions of the intervention's deltas, and a target as the vector they are
matched against: what ``interpret`` stores and ``locate`` ranks by, and what the screen ranks neurons by before any
is branched (``intervene --screen``)."""

from __future__ import annotations

import numpy as np

from xneuron_cli.config import Target
from xneuron_cli.errors import XNeuronError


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


#: Default alpha, as a share of the largest Impact Factor: the paper gives no value, and I_n carries the
#: attributes' units, so an absolute default could not fit every env. docs/method.md says why 0.02.
DEFAULT_ALPHA_SHARE = 0.02


def distances(pref: np.ndarray, target: np.ndarray) -> np.ndarray:
    """sum_m (P_{n,m} - t_m)^2 for every neuron, t the L1-normalised target."""
    t = target / np.abs(target).sum()
    return ((pref - t) ** 2).sum(axis=1)


def signed_distances(pref: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances to the target and to its negative; a neuron nearer the negative is used with a negative edit."""
    plus, minus = distances(pref, target), distances(pref, -target)
    return np.minimum(plus, minus), np.where(minus < plus, -1, 1).astype(np.int8)


def eq5_alpha(impact: np.ndarray, alpha: float | None) -> float:
    """Eq. 5's alpha: as given, or ``DEFAULT_ALPHA_SHARE`` of the largest Impact Factor."""
    return DEFAULT_ALPHA_SHARE * float(impact.max()) if alpha is None else float(alpha)


def eq5_pool(impact: np.ndarray, pref_factor: np.ndarray, alpha: float, beta: float) -> np.ndarray:
    """The neurons that pass Eq. 5 (I_n > alpha and P_n > beta), by flat index: the candidates and random draws' pool."""
    return np.flatnonzero((impact > alpha) & (pref_factor > beta))


def rank(impact: np.ndarray, pref_factor: np.ndarray, dist: np.ndarray, alpha: float, beta: float) -> np.ndarray:
    """Eq. 5 candidates, nearest first (ties broken by the smaller flat index)."""
    candidates = eq5_pool(impact, pref_factor, alpha, beta)
    return candidates[np.argsort(dist[candidates], kind="stable")]


def target_vector(target: Target, attribute_names: list[str], env: str) -> np.ndarray:
    """The target's desired change in the store's attribute order; unnamed attributes want 0."""
    if target.env and target.env != env:
        raise XNeuronError(f"target {target.name} is for env {target.env} but the store's env is {env}; use a target for {env}")
    unknown = [a for a in target.delta if a not in attribute_names]
    if unknown:
        shown = ", ".join(attribute_names[:12]) + (", ..." if len(attribute_names) > 12 else "")
        raise XNeuronError(f"target {target.name} names unknown attribute {unknown[0]!r}; {env} has: {shown}")
    vector = np.array([target.delta.get(a, 0.0) for a in attribute_names])
    if not np.abs(vector).sum() > 0:
        raise XNeuronError(f"target {target.name} asks for no change at all; give at least one non-zero delta")
    return vector
