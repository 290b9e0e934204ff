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


def _seed_with_episodes(rng, candidates=10, episodes=4, share=0.75):
    """One seed: its own held-out episodes (each with a difficulty every candidate faces) and candidates of varied
    skill; returns the candidates' verdicts and their per-episode passes."""
    difficulty = rng.normal(0.0, 1.0, episodes)
    skill = rng.normal(0.8, 0.8, candidates)
    passes = rng.random((candidates, episodes)) < 1 / (1 + np.exp(-2 * (skill[:, None] - difficulty[None, :])))
    return (passes.mean(axis=1) >= share).astype(float), passes.astype(float)


def test_resampling_held_out_episodes_covers_the_true_rate_and_is_wider():
    """Candidates of a seed share its few held-out episodes: the three-level interval (seeds, candidates, episodes)
    covers the population's rate at about 95% or more, and is wider than the two-level one, which treats the
    episodes as fixed."""
    truth_rng = np.random.default_rng(99)
    truth = np.mean([_seed_with_episodes(truth_rng, 50)[0].mean() for _ in range(4000)])
    rng = np.random.default_rng(5)
    covered, wider, trials = 0, 0, 150
    for t in range(trials):
        seeds = [_seed_with_episodes(rng) for _ in range(6)]
        groups, passes = [s[0] for s in seeds], [s[1] for s in seeds]
        three = bootstrap_mean(groups, replicates=400, seed=t, episodes=(passes, 0.75))
        two = bootstrap_mean(groups, replicates=400, seed=t)
        covered += three["low"] <= truth <= three["high"]
        wider += (three["high"] - three["low"]) >= (two["high"] - two["low"])
    assert covered / trials >= 0.93 and wider / trials >= 0.8, (covered, wider)


def test_episode_level_keeps_the_mean_and_the_pairing():
    groups = [[1.0, 0.0], [1.0, 1.0]]
    passes = [np.array([[1, 1, 0, 1], [0, 0, 1, 0]]), np.array([[1, 1, 1, 1], [1, 0, 1, 1]])]
    three = bootstrap_mean(groups, episodes=(passes, 0.75))
    assert three["mean"] == 0.75 and three["low"] <= 0.75 <= three["high"]
    # a candidate that passes every episode is always evoked, whatever episodes are drawn
    assert bootstrap_mean([[1.0], [1.0]], episodes=([np.ones((1, 4))] * 2, 0.75)) == {"mean": 1.0, "low": 1.0, "high": 1.0}
    with pytest.raises(ValueError, match="same held-out episodes"):
        bootstrap_difference(groups, groups, episodes_a=(passes, 0.75), episodes_b=([p[:, :3] for p in passes], 0.75))


def test_course_intervals_pair_each_episode_with_the_original_on_its_seed():
    from xneuron_cli.experiments.tables import course_intervals

    def row(method, checkpoints):  # per-episode results in a shuffled seed order: the pairing must go by seed
        seeds = [5, 3, 9, 1]
        return {"method": method, "per_episode": [{"seed": s, "checkpoints": c, "success": c == 3} for s, c in zip(seeds, checkpoints)]}

    original = row("original", [0, 1, 0, 2])
    steered = row("X-neuron", [2, 2, 1, 3])
    steered["per_episode"] = steered["per_episode"][::-1]
    passed, success, versus = course_intervals(steered, original)
    # by hand: mean (2+2+1+3)/4 = 2.0; success 1 of 4; the differences by seed are 2-0, 2-1, 1-0, 3-2 = 2, 1, 1, 1
    assert passed.startswith("2.0 [") and success.startswith("0.25 [")
    assert versus.startswith("+1.2 [+1.0, ")  # mean 1.25; no resample of (2, 1, 1, 1) goes below 1
    assert course_intervals(original, original)[2] == "-"
    same = course_intervals(row("copy", [0, 1, 0, 2]), original)[2]
    assert same == "+0.0 [+0.0, +0.0]"
