"""The edit estimates and the bounded search, on responses whose answer is known in closed form."""

import numpy as np
import pytest

from xneuron_cli.method.runner import heldout_seeds
from xneuron_cli.method.search import (
    Evaluation, best_of, bound_of, estimate, fine_tune, grid, projected_estimate, search, share,
)  # fmt: skip
from xneuron_cli.method.rollout import episode_seed


def test_estimate_is_i_times_target_norm_over_impact():
    # i = 10, ||(3, 4)|| = 5, I_n = 2  ->  ê = 25
    assert estimate(10.0, np.array([3.0, 4.0]), 2.0) == pytest.approx(25.0)


def test_projected_estimate_weighs_only_the_effect_along_the_target():
    # i = 2, target (1, 0), effect (0.5, 3): ê_p = 2 * 1 / 0.5 = 4, whatever the effect across the target
    assert projected_estimate(2.0, np.array([1.0, 0.0]), np.array([0.5, 3.0])) == pytest.approx(4.0)
    assert projected_estimate(2.0, np.array([1.0, 0.0]), np.array([-0.5, 3.0])) == pytest.approx(-4.0)


def test_bound_is_ten_times_the_larger_of_i_and_the_neurons_own_activations():
    tanh_like = np.linspace(-1, 1, 1001)
    assert bound_of(3.0, tanh_like) == pytest.approx(30.0)
    relu_like = np.concatenate([np.zeros(500), np.linspace(0, 50, 501)])  # |h| q99 = 49.0
    assert bound_of(3.0, relu_like) == pytest.approx(10 * np.percentile(relu_like, 99))


def loop(gain, curve=lambda e: e, fails=lambda e: False):
    """A closed loop whose change is gain * curve(e), failing where ``fails``: an analytic stand-in."""
    calls = []

    def evaluate_many(values):
        calls.append(list(values))
        return [Evaluation(v, np.asarray(gain, float) * curve(v), np.zeros((1, 1, len(gain))), 0, None, int(fails(v))) for v in values]

    return evaluate_many, calls


def test_the_grid_is_one_batch_and_a_linear_response_is_solved_inside_the_bound():
    evaluate_many, calls = loop([0.1, 0.02])
    target = np.array([1.0, 0.0])  # share(e) = 0.1 e: solved at e = 10
    result = search(evaluate_many, target, (1,), bound=64.0, tolerance=0.01, max_rounds=8)
    assert result.status == "reached" and result.best.value == pytest.approx(10.0, rel=0.01)
    assert calls[0] == grid(64.0, 1) and len(calls[0]) == 8  # round 1: the whole grid at once
    assert all(len(c) == 1 for c in calls[1:])  # then one value per refining round
    assert all(0 < v <= 64.0 for c in calls for v in c)


def test_the_search_never_leaves_its_bound_or_its_sign():
    # the asked change needs e = 1000, far past the bound: the unbounded secant would go there
    evaluate_many, calls = loop([0.001])
    result = search(evaluate_many, np.array([1.0]), (1,), bound=30.0, tolerance=0.1, max_rounds=8, extra=[1000.0, -5.0])
    assert all(0 < v <= 30.0 for c in calls for v in c)
    assert result.status == "not_reached"
    assert result.best.value == pytest.approx(30.0) and result.share == pytest.approx(0.03)


def test_an_unreachable_target_reports_not_reached_with_the_best_share():
    # saturates at 60% of the target
    evaluate_many, _ = loop([1.0], lambda e: 0.6 * np.tanh(e))
    result = search(evaluate_many, np.array([1.0]), (1,), bound=10.0, tolerance=0.1, max_rounds=8)
    assert result.status == "not_reached" and result.share == pytest.approx(0.6, abs=1e-3)


def test_a_response_of_the_other_sign_is_not_searched_without_allow_flip():
    evaluate_many, calls = loop([-0.5])
    target = np.array([1.0])
    kept = search(evaluate_many, target, (1,), bound=16.0, tolerance=0.05, max_rounds=8)
    assert kept.status == "not_reached" and all(v > 0 for c in calls for v in c)
    evaluate_many, calls = loop([-0.5])
    flipped = search(evaluate_many, target, (1, -1), bound=16.0, tolerance=0.05, max_rounds=8)
    assert flipped.status == "reached" and flipped.best.value == pytest.approx(-2.0, rel=0.05)


def test_the_smallest_value_is_taken_before_a_cliff():
    # share rises to 1 at e = 3, then collapses past e = 5 (a walker that stops): the first crossing wins
    evaluate_many, _ = loop([1.0], lambda e: e / 3.0 if e < 5 else -1.0)
    result = search(evaluate_many, np.array([1.0]), (1,), bound=40.0, tolerance=0.02, max_rounds=10)
    assert result.status == "reached" and result.best.value == pytest.approx(3.0, rel=0.02)


def test_a_value_that_makes_the_agent_fall_closes_the_bracket():
    # the target would be reached at e = 8, but from e = 6 on the agent falls: not reached, the best valid kept
    evaluate_many, calls = loop([1.0], lambda e: e / 8.0, fails=lambda e: e >= 6)
    result = search(evaluate_many, np.array([1.0]), (1,), bound=32.0, tolerance=0.05, max_rounds=10)
    assert result.status == "not_reached" and result.best.value < 6 and result.best.failed == 0
    assert result.share == pytest.approx(result.best.value / 8.0)
    assert max(v for c in calls[1:] for v in c) < 8.0  # refined between 4 and 8, below the cliff
    allowed = search(loop([1.0], lambda e: e / 8.0, fails=lambda e: e >= 6)[0], np.array([1.0]), (1,), 32.0, 0.05, 10, failure_ok=True)
    assert allowed.status == "reached" and allowed.best.value == pytest.approx(8.0, rel=0.05)


def test_heldout_seeds_are_reproducible_and_never_a_rollout_seed():
    rollout_seeds = [episode_seed(0, s) for s in range(8)]
    first = heldout_seeds(0, 6, rollout_seeds)
    assert first == heldout_seeds(0, 6, rollout_seeds) and len(set(first)) == 6
    assert not set(first) & set(rollout_seeds)
    assert heldout_seeds(1, 6, rollout_seeds) != first
    # a seed that would collide is skipped
    assert first[0] not in heldout_seeds(0, 6, [first[0]])


# -- the secant search of earlier versions (kept as evaluate's labelled variant) -----------------------------


def response(gain, curve=lambda e: e):
    return lambda e: Evaluation(e, np.asarray(gain) * curve(e), np.zeros((1, 1, len(gain))), 0)


def test_secant_linear_response_is_solved_in_two_evaluations():
    target = np.array([1.0, 0.0])
    history = fine_tune(response([0.1, 0.02]), target, start_value=3.0, max_iterations=12, tolerance=0.01)
    assert len(history) == 2 and history[-1].value == pytest.approx(10.0)
    assert share(history[-1].change, target) == pytest.approx(1.0)


def test_secant_flips_the_sign_for_a_closed_loop_that_answers_the_other_way():
    target = np.array([0.0, 2.0])
    history = fine_tune(response([0.0, -0.4]), target, start_value=1.0, max_iterations=12, tolerance=0.01)
    assert best_of(history, target).value == pytest.approx(-5.0)
