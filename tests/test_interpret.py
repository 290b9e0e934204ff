"""Eqs. 1-4 against values computed by hand."""

import numpy as np
import pytest

from xneuron_cli.method.effects import effect, impact, preference, preference_factor


def test_effect_is_the_mean_over_episodes_and_repeats():
    # (S=2, R=2, N=1, M=2): the four window sums of one neuron.
    delta = np.array([[[[1.0, 3.0]], [[3.0, 1.0]]], [[[5.0, -1.0]], [[-1.0, 1.0]]]])
    np.testing.assert_array_equal(effect(delta), [[2.0, 1.0]])


def test_effect_leaves_out_episodes_too_short_for_the_window():
    delta = np.array([[[[2.0, 4.0]]], [[[np.nan, np.nan]]]])
    np.testing.assert_array_equal(effect(delta), [[2.0, 4.0]])


def test_impact_preference_and_factor_by_hand():
    e = np.array([[2.0, 2.0, 0.0], [-1.0, 0.0, 0.0], [3.0, -1.0, 0.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(impact(e), [np.sqrt(8.0), 1.0, np.sqrt(10.0), 0.0])
    p = preference(e)
    np.testing.assert_allclose(p, [[0.5, 0.5, 0], [-1, 0, 0], [0.75, -0.25, 0], [0, 0, 0]])
    # P_n = 1 + (1/ln 3) sum |p| ln |p|:
    #   [.5, .5, 0]   -> 1 + 2 (.5 ln .5) / ln 3 = 1 - ln 2 / ln 3 = 0.369070
    #   [-1, 0, 0]    -> 1 (one attribute takes it all)
    #   [.75, -.25, 0]-> 1 + (.75 ln .75 + .25 ln .25) / ln 3 = 1 - 0.562335 / 1.098612 = 0.488141
    #   no effect     -> 0 (not the 1 that Eq. 4 alone would give)
    np.testing.assert_allclose(preference_factor(p), [0.369070, 1.0, 0.488141, 0.0], atol=1e-6)


def test_preference_factor_is_zero_when_all_attributes_share_equally():
    p = preference(np.array([[1.0, -1.0, 1.0, -1.0]]))
    assert preference_factor(p)[0] == pytest.approx(0.0, abs=1e-12)


def test_attribute_scale_is_the_rollout_std_and_one_for_constant_attributes():
    from xneuron_cli.method.effects import attribute_scale

    attrs = np.array([[[1.0, 5.0, 2.0], [3.0, 5.0, np.nan]]])  # (S=1, T=2, M=3)
    np.testing.assert_array_equal(attribute_scale(attrs, "none"), [1.0, 1.0, 1.0])
    np.testing.assert_allclose(attribute_scale(attrs, "std"), [1.0, 1.0, 1.0])  # std 1; constant -> 1; one value -> 0 -> 1
    attrs[0, :, 0] = [0.0, 4.0]
    assert attribute_scale(attrs, "std")[0] == 2.0
