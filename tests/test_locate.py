"""Eq. 5 and the preference matching against hand-computed values; bad targets."""

import numpy as np
import pytest

from xneuron_cli.config import Target, load_target
from xneuron_cli.errors import XNeuronError
from xneuron_cli.method.effects import distances, rank, target_vector

ATTRS = ["speed", "yaw_rate", "steering"]


def test_distance_to_the_normalised_target():
    pref = np.array([[0.0, 0.5, 0.5], [0.0, 1.0, 0.0], [-0.5, 0.5, 0.0]])
    target = np.array([0.0, 2.0, 2.0])  # normalised: [0, .5, .5]
    np.testing.assert_allclose(distances(pref, target), [0.0, 0.25 + 0.25, 0.25 + 0.0 + 0.25])


def test_rank_keeps_only_eq5_candidates_nearest_first():
    impact = np.array([5.0, 0.5, 5.0, 5.0])
    factor = np.array([0.9, 0.9, 0.05, 0.8])
    dist = np.array([0.3, 0.0, 0.0, 0.1])
    # neuron 1 fails I_n > 1, neuron 2 fails P_n > 0.1
    np.testing.assert_array_equal(rank(impact, factor, dist, alpha=1.0, beta=0.1), [3, 0])


def test_target_vector_fills_unnamed_attributes_with_zero():
    t = Target(name="turn_left", delta={"yaw_rate": 0.2})
    np.testing.assert_array_equal(target_vector(t, ATTRS, "metadrive-like"), [0.0, 0.2, 0.0])


@pytest.mark.parametrize(
    "target, message",
    [
        (Target(name="x", delta={"yaw": 1.0}), "unknown attribute 'yaw'"),
        (Target(name="x", env="gym:Ant-v4", delta={"speed": 1.0}), "is for env gym:Ant-v4"),
        (Target(name="x", delta={"speed": 0.0}), "no change at all"),
    ],
)
def test_bad_targets_are_refused(target, message):
    with pytest.raises(XNeuronError, match=message):
        target_vector(target, ATTRS, "metadrive-like")


@pytest.mark.parametrize(
    "text, message",
    [
        ("name: x\ndelta: {speed: 1\n", "malformed YAML at line"),
        ("- just\n- a list\n", "must be a YAML mapping"),
        ("name: x\n", "delta: Field required"),
        ("name: x\ndelta: {speed: fast}\n", "delta.speed"),
        ("name: x\ndelta: {speed: 1}\nextra: 2\n", "extra: Extra inputs"),
    ],
)
def test_malformed_target_files(tmp_path, text, message):
    path = tmp_path / "t.yaml"
    path.write_text(text)
    with pytest.raises(XNeuronError, match=message):
        load_target(path)


def test_shipped_targets_load():
    from helpers import TARGETS

    names = {p.stem for p in TARGETS.glob("*.yaml")}
    assert {"turn_left", "turn_right", "accelerate", "decelerate"} <= names
    for path in TARGETS.glob("*.yaml"):
        assert load_target(path).name == path.stem


def test_signed_matching_uses_the_negated_target_when_nearer():
    from xneuron_cli.method.effects import signed_distances

    pref = np.array([[0.0, -0.5, -0.5], [0.0, 0.5, 0.5], [1.0, 0.0, 0.0]])
    dist, sign = signed_distances(pref, np.array([0.0, 1.0, 1.0]))
    np.testing.assert_allclose(dist, [0.0, 0.0, 1.0 + 0.25 + 0.25])
    np.testing.assert_array_equal(sign, [-1, 1, 1])


def test_small_nnls_and_greedy_set_by_hand():
    from xneuron_cli.method.locate import select_set, small_nnls

    rows = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]])
    coef, residual = small_nnls(rows[[0, 1]], np.array([2.0, 3.0, 0.0]), signed=False)
    np.testing.assert_allclose(coef, [2.0, 3.0])
    assert residual == pytest.approx(0.0, abs=1e-12)
    # greedy: row 2 alone fits best (c = 2.5, residual sqrt(0.5)); adding row 1 (c = [2, 1]) fits exactly,
    # while adding row 0 would need a negative coefficient
    chosen, coef, residual = select_set(rows, np.array([0, 1, 2]), np.array([2.0, 3.0, 0.0]), k=3, signed=False)
    assert chosen == [2, 1]
    np.testing.assert_allclose(coef, [2.0, 1.0])
    assert residual == pytest.approx(0.0, abs=1e-12)
    # a target only reachable with a negative edit: none unsigned, -1 signed
    assert select_set(rows[:1], np.array([0]), np.array([-1.0, 0.0, 0.0]), k=1, signed=False)[0] == []
    chosen, coef, _ = select_set(rows[:1], np.array([0]), np.array([-1.0, 0.0, 0.0]), k=1, signed=True)
    assert chosen == [0] and coef[0] == pytest.approx(-1.0)


def test_a_target_that_asks_for_what_never_moves_is_warned_of(tmp_path):
    """Walker2d is planar: no neuron changes its yaw rate, so a target asking for a turn gets a warning."""
    from xneuron_cli.config import InterveneConfig, LocateConfig, RolloutConfig, Target
    from xneuron_cli.method.interpret import interpret
    from xneuron_cli.method.intervene import intervene
    from xneuron_cli.method.locate import locate
    from xneuron_cli.method.rollout import rollout
    from xneuron_cli.store import Store

    store = Store(tmp_path / "walker")
    rollout(store, RolloutConfig(env="gym:Walker2d-v5", episodes=1, steps=20), "walker2d-forward")
    intervene(store, InterveneConfig(window=1, repeats=1))
    interpret(store)
    with pytest.warns(RuntimeWarning, match="asks to change yaw_rate, which no neuron changed"):
        locate(store, Target(name="turn", delta={"yaw_rate": 0.5, "vel_x": 0.1}), LocateConfig())
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        locate(store, Target(name="faster", delta={"vel_x": 0.5}), LocateConfig())
