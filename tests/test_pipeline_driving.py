"""The whole pipeline on metadrive-like with the bundled policy: the paper's premise, end to end.

The bundled policy never changes lanes on its own; editing the located X-neuron must make it turn.
"""

from __future__ import annotations

import numpy as np
import pytest

from helpers import TARGETS
from xneuron_cli.config import InterveneConfig, RolloutConfig, load_target
from xneuron_cli.method.edit import edit
from xneuron_cli.method.interpret import interpret
from xneuron_cli.method.intervene import intervene
from xneuron_cli.sim.branching import Edit, branch, branches
from xneuron_cli.method.locate import locate
from xneuron_cli.method.rollout import rollout, run_episode
from xneuron_cli.sim.pair import open_pair
from xneuron_cli.sim.snapshots import replay
from xneuron_cli.store import Store


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    store = Store(tmp_path_factory.mktemp("drive") / "run")
    rollout(store, RolloutConfig(env="metadrive-like", episodes=4, steps=120, seed=0), "metadrive-like")
    intervene(store, InterveneConfig(window=1, repeats=4))
    interpret(store)
    return store


def test_zero_intervention_is_exact_on_highway_env(tmp_path):
    store = Store(tmp_path / "zero")
    rollout(store, RolloutConfig(env="metadrive-like", env_kwargs={"density": 2}, episodes=1, steps=40, seed=7), "metadrive-like")
    intervene(store, InterveneConfig(magnitude=0.0, window=2, repeats=2))
    assert np.all(store.group("intervene")["delta"][:] == 0.0)


def test_the_bundled_policy_keeps_its_lane(drive):
    attrs = drive.group("rollout")["attributes"][:]
    names = drive.group("rollout").attrs["attribute_names"]
    speed, offset = attrs[..., names.index("speed")], attrs[..., names.index("lateral_offset")]
    assert np.nanmean(speed[:, 20:]) > 15.0
    assert np.nanmax(np.abs(offset)) < 1.0  # never more than 1 m from its lane centre: no lane change


@pytest.mark.parametrize("name, sign", [("turn_left", +1), ("turn_right", -1)])
def test_located_neuron_turns_the_car_while_speed_holds(drive, name, sign):
    target = load_target(TARGETS / f"{name}.yaml")
    located = locate(drive, target)
    result = edit(drive, target)
    assert result["neuron"] == located["candidates"][0]["neuron"]
    achieved = result["achieved_change"]
    # the edit turns the car the asked way, by at least half the asked yaw rate ...
    assert sign * achieved["yaw_rate"] >= 0.5 * abs(target.delta["yaw_rate"])
    assert sign * achieved["heading"] > 0
    # ... while the speed holds (within 3% of the rollout's mean speed)
    speed = np.nanmean(drive.group("rollout")["attributes"][..., 0])
    assert abs(achieved["speed"]) < 0.03 * speed
    assert result["iterations"] >= 1 and result["estimate"] > 0


def test_accelerate_and_decelerate(drive):
    for name, sign in [("accelerate", +1), ("decelerate", -1)]:
        target = load_target(TARGETS / f"{name}.yaml")
        locate(drive, target)
        result = edit(drive, target)
        assert sign * result["achieved_change"]["acceleration"] > 0.5
        assert abs(result["achieved_change"]["yaw_rate"]) < 0.05


def test_lockstep_equals_one_branch_at_a_time_on_highway_env():
    """Lockstep copies of the env (restored by unpickling) give the one-branch attributes bit for bit."""
    env, pol = open_pair("metadrive-like", {"density": 2}, "metadrive-like")
    rec = run_episode(env, pol, 5, 30)
    snap = replay(env, 5, rec["actions"], rec["observations"], 20, {20})[20]
    offsets = np.zeros((32, pol.n_neurons), np.float32)
    offsets[np.arange(32), np.arange(32) * 8] = 10 * float(np.nanmean(np.abs(rec["activations"])))
    got = branches(env, pol, snap, Edit(offsets), 3).attributes
    for row, offset in enumerate(offsets):
        np.testing.assert_array_equal(got[row], branch(env, pol, snap, Edit(offset), 3).attributes)
    assert np.abs(got - rec["attributes"][20:23]).max() > 0  # the interventions did something
