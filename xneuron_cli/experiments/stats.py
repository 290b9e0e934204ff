"""Intervals for the evaluation tables: a cluster bootstrap of means and of paired differences.

A cell of a table is a mean over rollout seeds and, within each seed, over candidates (0/1: did it evoke
the behaviour on the held-out episodes). Candidates of one seed share its rollout, its interpretation and its
held-out episodes, so they are not independent draws: the bootstrap resamples seeds first, then candidates
within each drawn seed, and, where the candidates' per-episode verdicts are given, the seed's held-out episodes
too (one draw of episodes per drawn seed, shared by its candidates, which is how they share them), each
candidate's verdict recomputed on the drawn episodes. Without that third level an interval treats the few
held-out episodes as fixed; on a walking gait they are a small sample of a noisy outcome (another CPU's
rounding, a fresh draw of the same chaos, moved cells by more than two-level intervals allowed). A difference
of two methods is paired by seed and by episode draw (both use the same rollout and held-out episodes).
Resampling every level is conservative when a level hardly varies (its spread is counted again at the next):
on synthetic cases the 95% intervals cover 95-100% of the time (tests/test_stats.py), which with three seeds
is the safer error to make.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

REPLICATES = 2000
LEVEL = 0.95

#: Per seed, a (candidates, episodes) matrix of 0/1 held-out verdicts, and the share of episodes a candidate must
#: pass to count as evoking (the behaviour's ``episodes_share``).
Episodes = tuple[Sequence[np.ndarray], float]


def _episode_draws(episodes: Episodes | None, seeds: np.ndarray, rng: np.random.Generator) -> list[np.ndarray] | None:
    """Per seed g, the held-out episodes each replicate draws for each seed slot: (replicates, slots, E_g) indices."""
    if episodes is None:
        return None
    replicates, width = seeds.shape
    return [rng.integers(m.shape[1], size=(replicates, width, m.shape[1])) if m.shape[1] else np.zeros((replicates, width, 0), int)
            for m in episodes[0]]  # fmt: skip


def _replicate_means(groups: Sequence[np.ndarray], seeds: np.ndarray, rng: np.random.Generator, episodes: Episodes | None = None,
                     draws: list[np.ndarray] | None = None) -> np.ndarray:  # fmt: skip
    """Means of resampled data, one per row of ``seeds`` (the drawn cluster indices of each replicate): each drawn
    cluster resampled anew, with replacement, to its own size; with ``episodes``, each candidate's value is its
    verdict on the episodes ``draws`` picked for that slot."""
    replicates, width = seeds.shape
    sums = np.empty((len(groups), replicates, width))  # sums[g, r, p]: a fresh resample of group g
    for g, values in enumerate(groups):
        picks = rng.integers(len(values), size=(replicates, width, len(values)))
        if episodes is None:
            sums[g] = values[picks].sum(axis=2)
            continue
        passes, need = np.asarray(episodes[0][g], np.float64), episodes[1]
        if passes.shape[1]:
            verdicts = passes[:, draws[g]].mean(axis=3) >= need - 1e-12  # (candidates, replicates, slots)
        else:
            verdicts = np.zeros((len(values), replicates, width), bool)
        rows, cols = np.arange(replicates)[:, None, None], np.arange(width)[None, :, None]
        sums[g] = verdicts[picks, rows, cols].sum(axis=2)
    sizes = np.array([len(v) for v in groups])
    rows, cols = np.arange(replicates)[:, None], np.arange(width)[None, :]
    return sums[seeds, rows, cols].sum(axis=1) / sizes[seeds].sum(axis=1)


def _interval(samples: np.ndarray, level: float) -> tuple[float, float]:
    tail = (1.0 - level) / 2.0
    return float(np.quantile(samples, tail)), float(np.quantile(samples, 1.0 - tail))


def _checked(groups: Sequence[Sequence[float]], episodes: Episodes | None) -> tuple[list[np.ndarray], Episodes | None]:
    kept = [k for k, g in enumerate(groups) if len(g)]
    out = [np.asarray(groups[k], np.float64) for k in kept]
    if episodes is None:
        return out, None
    matrices = [np.asarray(episodes[0][k], np.float64).reshape(len(groups[k]), -1) for k in kept]
    return out, (matrices, float(episodes[1]))


def bootstrap_mean(groups: Sequence[Sequence[float]], replicates: int = REPLICATES, level: float = LEVEL, seed: int = 0,
                   episodes: Episodes | None = None) -> dict:  # fmt: skip
    """Mean of all values of ``groups`` (one group per seed) and its percentile interval: ``{mean, low, high}``.

    ``episodes`` (per group the candidates' per-episode verdicts, and the share needed) adds the third level.
    With a single group the seeds cannot be resampled, and the interval is over candidates (and episodes) only
    (narrower than the truth: say so where it is shown).
    """
    groups, episodes = _checked(groups, episodes)
    mean = float(np.concatenate(groups).mean())
    rng = np.random.default_rng(seed)
    seeds = rng.integers(len(groups), size=(replicates, len(groups)))
    draws = _episode_draws(episodes, seeds, rng)
    low, high = _interval(_replicate_means(groups, seeds, rng, episodes, draws), level)
    return {"mean": mean, "low": low, "high": high}


def bootstrap_difference(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]], replicates: int = REPLICATES,
                         level: float = LEVEL, seed: int = 0, episodes_a: Episodes | None = None,
                         episodes_b: Episodes | None = None) -> dict:  # fmt: skip
    """Mean of ``a`` minus mean of ``b`` (groups paired by seed: ``a[k]`` and ``b[k]`` share seed k and its held-out
    episodes) and its interval. The episode level is used only when both sides give it (the same draws for both)."""
    if len(a) != len(b):
        raise ValueError("paired groups need the same seeds")
    if episodes_a is None or episodes_b is None:
        episodes_a = episodes_b = None
    elif any(np.shape(x)[1:] != np.shape(y)[1:] for x, y in zip(episodes_a[0], episodes_b[0])):
        raise ValueError("paired groups need the same held-out episodes")
    ga, gb = [np.asarray(g, np.float64) for g in a], [np.asarray(g, np.float64) for g in b]
    if episodes_a is not None:
        episodes_a = ([np.asarray(m, np.float64).reshape(len(g), -1) for m, g in zip(episodes_a[0], ga)], float(episodes_a[1]))
        episodes_b = ([np.asarray(m, np.float64).reshape(len(g), -1) for m, g in zip(episodes_b[0], gb)], float(episodes_b[1]))
    mean = float(np.concatenate(ga).mean() - np.concatenate(gb).mean())
    rng = np.random.default_rng(seed)
    seeds = rng.integers(len(ga), size=(replicates, len(ga)))
    draws = _episode_draws(episodes_a, seeds, rng)
    diff = _replicate_means(ga, seeds, rng, episodes_a, draws) - _replicate_means(gb, seeds, rng, episodes_b, draws)
    low, high = _interval(diff, level)
    return {"mean": mean, "low": low, "high": high}
