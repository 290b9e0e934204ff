"""Intervals for the evaluation tables: a two-level (cluster) bootstrap of means and of paired differences.

A cell of a table is a mean over rollout seeds and, within each seed, over candidates (0/1: did it evoke
the behaviour). Candidates of one seed share its rollout, its interpretation and its held-out episodes, so
they are not independent draws: the bootstrap resamples seeds first, then candidates within each drawn
seed. A difference of two methods is paired by seed (both use the same rollout and held-out episodes), so
the same seeds are drawn for both. Resampling both levels is conservative when the seeds hardly differ
(the within-seed spread is counted twice): on synthetic cases the 95% intervals cover 95-100% of the time
(tests/test_stats.py), which with three seeds is the safer error to make.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

REPLICATES = 2000
LEVEL = 0.95


def _replicate_means(groups: Sequence[np.ndarray], seeds: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Means of resampled data, one per row of ``seeds`` (the drawn cluster indices of each replicate): each drawn
    cluster resampled anew, with replacement, to its own size."""
    replicates, width = seeds.shape
    sums = np.empty((len(groups), replicates, width))  # sums[g, r, p]: a fresh resample of group g
    for g, values in enumerate(groups):
        picks = rng.integers(len(values), size=(replicates, width, len(values)))
        sums[g] = values[picks].sum(axis=2)
    sizes = np.array([len(v) for v in groups])
    rows, cols = np.arange(replicates)[:, None], np.arange(width)[None, :]
    return sums[seeds, rows, cols].sum(axis=1) / sizes[seeds].sum(axis=1)


def _interval(samples: np.ndarray, level: float) -> tuple[float, float]:
    tail = (1.0 - level) / 2.0
    return float(np.quantile(samples, tail)), float(np.quantile(samples, 1.0 - tail))


def bootstrap_mean(groups: Sequence[Sequence[float]], replicates: int = REPLICATES, level: float = LEVEL, seed: int = 0) -> dict:
    """Mean of all values of ``groups`` (one group per seed) and its percentile interval: ``{mean, low, high}``.

    With a single group the seeds cannot be resampled, and the interval is over candidates only (narrower
    than the truth: say so where it is shown).
    """
    groups = [np.asarray(g, np.float64) for g in groups if len(g)]
    mean = float(np.concatenate(groups).mean())
    rng = np.random.default_rng(seed)
    seeds = rng.integers(len(groups), size=(replicates, len(groups)))
    low, high = _interval(_replicate_means(groups, seeds, rng), level)
    return {"mean": mean, "low": low, "high": high}


def bootstrap_difference(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]], replicates: int = REPLICATES,
                         level: float = LEVEL, seed: int = 0) -> dict:  # fmt: skip
    """Mean of ``a`` minus mean of ``b`` (groups paired by seed: ``a[k]`` and ``b[k]`` share seed k) and its interval."""
    if len(a) != len(b):
        raise ValueError("paired groups need the same seeds")
    ga, gb = [np.asarray(g, np.float64) for g in a], [np.asarray(g, np.float64) for g in b]
    mean = float(np.concatenate(ga).mean() - np.concatenate(gb).mean())
    rng = np.random.default_rng(seed)
    seeds = rng.integers(len(ga), size=(replicates, len(ga)))
    diff = _replicate_means(ga, seeds, rng) - _replicate_means(gb, seeds, rng)
    low, high = _interval(diff, level)
    return {"mean": mean, "low": low, "high": high}
