"""Steering vectors and random directions as units (``xneuron directions``, ``intervene --units directions``)."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import cli
from xneuron_cli.config import DirectionsConfig, EditConfig, InterveneConfig, RolloutConfig, Target
from xneuron_cli.method.directions import directions, steering_direction, unit_index
from xneuron_cli.method.edit import edit
from xneuron_cli.method.interpret import interpret
from xneuron_cli.method.intervene import intervene
from xneuron_cli.method.locate import locate
from xneuron_cli.method.rollout import rollout
from xneuron_cli.store import Store
from xneuron_cli.store.records import DirectionsInfo, RolloutInfo

CHEETAH = "gym:HalfCheetah-v5"
SPEED_UP = Target(name="speed_up", delta={"speed": 1.0})


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("directions")
    store = Store(tmp / "run")
    rollout(store, RolloutConfig(env=CHEETAH, episodes=2, steps=60, seed=0), "halfcheetah-forward")
    return store


def test_steering_direction_is_the_mean_difference_of_the_extreme_steps_by_hand():
    rng = np.random.default_rng(0)
    attributes = rng.normal(size=(400, 3))
    activations = rng.normal(size=(400, 5))
    got = steering_direction(activations, attributes, np.array([0.0, 2.0, 0.0]), 0.25)
    high = attributes[:, 1] >= np.sort(attributes[:, 1])[-100]  # the target names attribute 1 alone: rank by it
    low = attributes[:, 1] <= np.sort(attributes[:, 1])[99]
    np.testing.assert_allclose(got, activations[high].mean(axis=0) - activations[low].mean(axis=0), rtol=1e-12)


def test_random_directions_have_the_asked_norm_in_their_layer_and_are_seeded(recorded, tmp_path):
    store = recorded
    info = directions(store, DirectionsConfig(kind="random", count=8, norm=2.5, layers=[1], seed=3))
    d = store.read("directions", "directions")
    assert d.shape == (8, 512) and info.unit_names == [f"r1:{j}" for j in range(8)]
    np.testing.assert_allclose(np.linalg.norm(d.astype(np.float64), axis=1), 2.5, rtol=1e-6)
    assert not d[:, :256].any()
    np.testing.assert_allclose(info.norms, 2.5, rtol=1e-6)
    cosines = (d @ d.T) / 2.5**2
    assert np.abs(cosines[~np.eye(8, dtype=bool)]).max() < 0.4  # 256-d random directions are nearly orthogonal
    other = Store(tmp_path / "other")
    other.copy_step(store, "rollout")
    directions(other, DirectionsConfig(kind="random", count=8, norm=2.5, layers=[1], seed=3))
    np.testing.assert_array_equal(other.read("directions", "directions"), d)  # the same seed, bit for bit


def test_steering_vectors_are_units_that_locate_and_edit_work_on(recorded, tmp_path):
    store = Store(tmp_path / "steer")
    store.copy_step(recorded, "rollout")
    info = directions(store, DirectionsConfig(kind="steering", targets=[SPEED_UP, "stop"]))
    assert info.unit_names == ["s0:speed_up", "s0:stop", "s1:speed_up", "s1:stop"]
    acts = store.read("rollout", "activations").reshape(-1, 512).astype(np.float64)
    attrs = store.read("rollout", "attributes").reshape(acts.shape[0], -1)
    speed = RolloutInfo.read(store).attribute_names.index("speed")
    want = steering_direction(acts[:, :256], attrs, np.eye(attrs.shape[1])[speed], 0.25) / np.abs(acts).mean()
    np.testing.assert_allclose(store.read("directions", "directions")[0, :256], want, rtol=1e-5)
    np.testing.assert_allclose(store.read("directions", "directions")[1], -store.read("directions", "directions")[0], atol=1e-6)
    intervene(store, InterveneConfig(window=1, repeats=2, units="directions"))
    interpret(store)
    assert list(store.dataset("interpret").direction.values) == info.unit_names
    ranked = locate(store, SPEED_UP)
    assert {c["neuron"] for c in ranked.candidates} <= set(info.unit_names)
    result = edit(store, SPEED_UP, EditConfig(episodes=2, max_iterations=3, start=30, duration=10, heldout=1))
    assert result.neuron in info.unit_names and len(result.edits) == 256
    assert unit_index(store, "s1:stop") == 3


def test_an_edit_bound_holds_the_offset_in_activation_space_whatever_the_units_length(recorded, tmp_path):
    """A unit's bound on |e| scales as 1 / |v|, so |e v| is bounded alike for long and short units; a neuron's is
    search.bound_of on its own activations."""
    from xneuron_cli.method.edit import neuron_candidate
    from xneuron_cli.method.search import bound_of
    from xneuron_cli.store.records import InterveneInfo

    bounds = {}
    for norm in (1.0, 3.0):
        store = Store(tmp_path / f"norm{norm}")
        store.copy_step(recorded, "rollout")
        directions(store, DirectionsConfig(kind="random", count=2, norm=norm, layers=[1], seed=3))
        intervene(store, InterveneConfig(window=1, repeats=1, units="directions"))
        interpret(store)
        bounds[norm] = [neuron_candidate(store, j, None, 1).bound for j in range(2)]
    np.testing.assert_allclose(np.multiply(bounds[3.0], 3.0), bounds[1.0], rtol=1e-6)
    neurons = Store(tmp_path / "neurons")
    neurons.copy_step(recorded, "rollout")
    intervene(neurons, InterveneConfig(window=1, repeats=1))
    interpret(neurons)
    i = InterveneInfo.read(neurons).magnitude
    assert neuron_candidate(neurons, 300, None, 1).bound == bound_of(i, neurons.read("rollout", "activations")[:, :, 300])


def test_directions_cli_and_bad_input(recorded, tmp_path):
    store = tmp_path / "c"
    Store(store).copy_step(recorded, "rollout")
    done = cli("directions", "--store", store, "--kind", "random", "--count", "4", "--norm", "0.5", check=True)
    assert "8 random directions, norms 0.5-0.5" in done.stdout
    bad = cli("directions", "--store", store, "--kind", "steering", "--force")
    assert bad.returncode != 0 and "steering directions need at least one target" in bad.stderr and "Traceback" not in bad.stderr
    assert DirectionsInfo.read(Store(store)).unit_names[:2] == ["r0:0", "r0:1"]  # the refused run lost nothing
