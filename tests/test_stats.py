"""Bootstrap intervals: they cover the true mean of a synthetic case at about the nominal rate."""

import numpy as np
import pytest

from xneuron_cli.experiments.stats import bootstrap_difference, bootstrap_mean


def test_mean_interval_brackets_the_mean_and_is_reproducible():
    groups = [[1, 0, 1, 1], [0, 0, 1, 0], [1, 1, 1, 0]]
    a = bootstrap_mean(groups)
    assert a == bootstrap_mean(groups) and a["mean"] == pytest.approx(7 / 12)
    assert a["low"] <= a["mean"] <= a["high"] and a["high"] - a["low"] > 0.1


def test_mean_interval_covers_the_true_mean_at_about_95_percent():
    # 10 seeds x 10 candidates, a per-seed success rate drawn around 0.6: a two-level case with a known mean
    rng = np.random.default_rng(0)
    covered, trials = 0, 200
    for t in range(trials):
        rates = np.clip(rng.normal(0.6, 0.1, size=10), 0, 1)
        groups = [rng.random(10) < p for p in rates]
        i = bootstrap_mean(groups, replicates=400, seed=t)
        covered += i["low"] <= 0.6 <= i["high"]
    assert 0.90 <= covered / trials <= 1.0  # the two-level bootstrap is a little conservative (docstring)


def test_paired_difference_covers_a_known_difference():
    rng = np.random.default_rng(1)
    covered, trials = 0, 200
    for t in range(trials):
        a = [rng.random(10) < 0.7 for _ in range(10)]
        b = [rng.random(10) < 0.3 for _ in range(10)]
        d = bootstrap_difference(a, b, replicates=400, seed=t)
        covered += d["low"] <= 0.4 <= d["high"]
    assert 0.90 <= covered / trials <= 1.0  # the two-level bootstrap is a little conservative (docstring)
    with pytest.raises(ValueError, match="same seeds"):
        bootstrap_difference([[1]], [[1], [0]])
