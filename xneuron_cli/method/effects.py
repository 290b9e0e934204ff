"""Eqs. 1-4 of the paper as plain functions of the intervention's deltas: what ``interpret`` stores, and what the
screen ranks neurons by before any is branched (``intervene --screen``)."""

from __future__ import annotations

import numpy as np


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
