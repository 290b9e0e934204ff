"""The bundled locomotion zoo: each policy is small, reaches its documented return, and runs the whole pipeline."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import TARGETS

from xneuron_cli.config import EditConfig, InterveneConfig, LocateConfig, RolloutConfig, load_target
from xneuron_cli.method.edit import edit
from xneuron_cli.method.interpret import interpret
from xneuron_cli.method.intervene import intervene
from xneuron_cli.method.locate import locate
from xneuron_cli.policies import BUNDLED, DATA
from xneuron_cli.method.rollout import rollout
from xneuron_cli.store import Store
from xneuron_cli.training.locomotion import EVAL_SEED0, evaluate

ZOO = ["halfcheetah-forward", "walker2d-forward", "ant-forward", "ant-bodyframe"]
#: Episodes (seeds 1000, 1001, ...) a bundled policy is checked on: one episode's return is a draw that another
#: CPU's rounding makes afresh (ant-bodyframe's seed 1000: 2538 on one machine, 1323 on another), so the check is
#: on the mean of a few, against the documented spread.
EPISODES = 3


def documented(name: str) -> dict:
    return json.loads((DATA / BUNDLED[name][0]).with_suffix(".json").read_text())["evaluation"]


@pytest.mark.parametrize("name", ZOO)
def test_bundled_policy_is_small_and_reaches_its_documented_return(name):
    """The mean return of a few episodes lies within 2.5 standard errors of the documented mean (the documented
    spread over 10 seeds, plus 2% of it), and a policy documented as walking forward does so."""
    file, env, _ = BUNDLED[name]
    assert (DATA / file).stat().st_size < 2_000_000
    doc = documented(name)
    assert doc["seeds"][0] == EVAL_SEED0 and len(doc["seeds"]) == 10
    got = evaluate(name, env, episodes=EPISODES)
    slack = 2.5 * doc["std_return"] / np.sqrt(EPISODES) + 0.02 * abs(doc["mean_return"])
    assert abs(got["mean_return"] - doc["mean_return"]) <= slack, (got["returns"], doc["mean_return"], doc["std_return"])
    if doc["mean_distance_x"] > 10:  # documented as walking forward: it does so here too
        assert got["mean_distance_x"] > 0.25 * doc["mean_distance_x"]
    if name == "ant-bodyframe":  # its quality target: >= 1.5 m/s along its own heading
        assert doc["mean_forward_speed"] >= 1.5 and got["mean_forward_speed"] >= 1.5


@pytest.mark.parametrize("name, target", [("halfcheetah-forward", "speed_up"), ("walker2d-forward", "stop"),
                                          ("ant-forward", "locomotion_turn_left"), ("ant-bodyframe", "turn_left_gentle")])  # fmt: skip
def test_bundled_policy_runs_through_the_pipeline(tmp_path, name, target):
    store = Store(tmp_path / name)
    rollout(store, RolloutConfig(env=BUNDLED[name][1], episodes=1, steps=50, seed=0), name)
    intervene(store, InterveneConfig(window=1, repeats=2))
    interpret(store)
    goal = load_target(TARGETS / f"{target}.yaml")
    located = locate(store, goal, LocateConfig(top=3))
    result = edit(store, goal, EditConfig(max_iterations=2))
    roll = store.group("rollout")
    assert roll["activations"].shape == (1, 50, 512) and np.nanmax(np.abs(roll["activations"][:])) <= 1.0
    assert np.any(store.group("intervene")["delta"][:] != 0.0)  # perturbing the neurons moves the body
    assert result["tried"][0]["neuron"] == located["candidates"][0]["neuron"] and 1 <= result["iterations"] <= 2
    assert result["neuron"] in [c["neuron"] for c in located["candidates"]] and abs(result["value"]) <= result["bound"]
    if name == "halfcheetah-forward":  # it runs along its torso's own x axis
        assert np.nanmean(roll["attributes"][0, 10:, 0]) > 0.3


def test_halfcheetah_forward_speed_is_read_in_the_torso_frame():
    """vel_x is the torso's own forward speed: on a level-ish run it tracks the world x velocity, not 0."""
    from xneuron_cli.sim.pair import open_pair

    env, policy = open_pair("gym:HalfCheetah-v5", {}, "halfcheetah-forward")
    obs, speeds, world = env.reset(0), [], []
    for _ in range(60):
        obs, _, _, _ = env.step(policy.act(obs)[0])
        speeds.append(env.attributes()[0])
        world.append(env.env.data.qvel[0])
    env.close()
    assert np.corrcoef(speeds, world)[0, 1] > 0.8 and np.mean(speeds) > 0.3


def test_policies_lists_each_zoo_policy_with_its_measured_figures():
    """``xneuron policies`` prints the measurement in each policy's .json, so the listing cannot go stale."""
    from helpers import cli

    proc = cli("policies", check=True)
    listed = proc.stdout
    assert "settotalmass" not in proc.stdout + proc.stderr  # MuJoCo's deprecation notes on HalfCheetah's XML are dropped
    for name in ZOO:
        doc = documented(name)
        block = " ".join(listed[listed.index(name) :].split())  # rich may wrap the lines
        assert f"measured: {doc['mean_return']:.0f} ± {doc['std_return']:.0f} return over 10 seeds" in block
        assert f"{doc['falls']}/10 falls" in block
