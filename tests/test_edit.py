"""The edit estimate and the fine-tuning search, on responses whose answer is known in closed form."""

import numpy as np
import pytest

from xneuron_cli.edit import Evaluation, best_of, estimate, fine_tune, share


def test_estimate_is_i_times_target_norm_over_impact():
    # i = 10, ||(3, 4)|| = 5, I_n = 2  ->  ê = 25
    assert estimate(10.0, np.array([3.0, 4.0]), 2.0) == pytest.approx(25.0)


def response(gain, curve=lambda e: e):
    """A closed loop whose change is gain * curve(e): an analytic stand-in for a numeric routine's input."""
    return lambda e: Evaluation(e, np.asarray(gain) * curve(e), np.zeros((1, 1, len(gain))), 0)


def test_linear_response_is_solved_in_two_evaluations():
    target = np.array([1.0, 0.0])
    history = fine_tune(response([0.1, 0.02]), target, start_value=3.0, max_iterations=12, tolerance=0.01)
    assert len(history) == 2 and history[-1].value == pytest.approx(10.0)
    assert share(history[-1].change, target) == pytest.approx(1.0)


def test_a_closed_loop_that_answers_the_other_way_flips_the_sign():
    target = np.array([0.0, 2.0])
    history = fine_tune(response([0.0, -0.4]), target, start_value=1.0, max_iterations=12, tolerance=0.01)
    assert best_of(history, target).value == pytest.approx(-5.0)


def test_saturating_response_converges_within_tolerance():
    target = np.array([0.5])
    history = fine_tune(response([1.0], np.tanh), target, start_value=0.2, max_iterations=12, tolerance=0.02)
    best = best_of(history, target)
    assert abs(share(best.change, target) - 1.0) <= 0.02
    assert best.value == pytest.approx(np.arctanh(0.5), rel=0.05)


def test_an_edit_that_does_nothing_is_grown_and_the_budget_is_kept():
    target = np.array([1.0])
    history = fine_tune(response([0.0]), target, start_value=1.0, max_iterations=5, tolerance=0.1)
    assert [h.value for h in history] == [1.0, 2.0, 4.0, 8.0, 16.0]
