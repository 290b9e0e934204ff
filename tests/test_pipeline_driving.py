"""The whole pipeline on metadrive-like with the bundled policy: the paper's premise, end to end.

The bundled policy never changes lanes on its own; editing the located X-neuron must make it turn.
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import TARGETS
from xneuron_cli.config import load_target
from xneuron_cli.edit import edit
from xneuron_cli.interpret import interpret
from xneuron_cli.intervene import branch, branches, intervene
from xneuron_cli.locate import locate
from xneuron_cli.rollout import rollout, run_episode
from xneuron_cli.session import open_pair, replay
from xneuron_cli.store import Store


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    store = Store(tmp_path_factory.mktemp("drive") / "run")
    rollout(store, "metadrive-like", "metadrive-like", episodes=4, steps=120, seed=0)
    intervene(store, window=1, repeats=4)
    interpret(store)
    return store


def test_zero_intervention_is_exact_on_highway_env(tmp_path):
    store = Store(tmp_path / "zero")
    rollout(store, "metadrive-like", "metadrive-like", episodes=1, steps=40, seed=7, env_kwargs={"density": 2})
    intervene(store, magnitude=0.0, window=2, repeats=2)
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
    located, _ = locate(drive, target)
    result, _ = edit(drive, target)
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
        result, _ = edit(drive, load_target(TARGETS / f"{name}.yaml"))
        assert sign * result["achieved_change"]["acceleration"] > 0.5
        assert abs(result["achieved_change"]["yaw_rate"]) < 0.05


def test_lockstep_equals_one_branch_at_a_time_on_highway_env():
    """Lockstep copies of the env (restored by unpickling) give the one-branch attributes bit for bit."""
    env, pol = open_pair("metadrive-like", {"density": 2}, "metadrive-like")
    rec = run_episode(env, pol, 5, 30)
    snap = replay(env, 5, rec["actions"], rec["observations"], 20, {20})[20]
    offsets = np.zeros((32, pol.n_neurons), np.float32)
    offsets[np.arange(32), np.arange(32) * 8] = 10 * float(np.nanmean(np.abs(rec["activations"])))
    got = branches(env, pol, snap, offsets, 3)
    for row, offset in enumerate(offsets):
        np.testing.assert_array_equal(got[row], branch(env, pol, snap, offset, 3, every_step=False)[0])
    assert np.abs(got - rec["attributes"][20:23]).max() > 0  # the interventions did something
