"""Twin neurons of a mirror-equivariant policy (``method/twins.py``) and ``locate --twins``, which tries them."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import cli
from test_mirror import ENV, reflect_state

from xneuron_cli.config import CourseTune, InterveneConfig, LocateConfig, Method, RolloutConfig, Target
from xneuron_cli.envs import make_env
from xneuron_cli.errors import XNeuronError
from xneuron_cli.experiments.control import course_located
from xneuron_cli.experiments.locating import candidates
from xneuron_cli.method.interpret import interpret
from xneuron_cli.method.intervene import intervene
from xneuron_cli.method.locate import locate, ranking
from xneuron_cli.method.rollout import rollout
from xneuron_cli.method.twins import alternate, find_twins, mirrored_target
from xneuron_cli.policies import load_policy
from xneuron_cli.store import Store
from xneuron_cli.training.mirror import apply

STUDENT = "checkpoints/ant-mirror-distilled.zip"


def _half_swap(n: int) -> int:
    """The tied actor's twin rule, written out: unit i and i + 128 of each 256-unit layer."""
    return n // 256 * 256 + (n % 256 + 128) % 256


def test_the_attribute_mirror_is_the_reflected_states_attributes():
    """A state and its reflection (after 15 steps of a real walk): each attribute of the one is the declared mirror
    of the other's, to float64 rounding."""
    seen, reflected = make_env(ENV, {}), make_env(ENV, {})
    policy = load_policy(STUDENT, seen.action_low, seen.action_high)
    obs = seen.reset(3)
    for _ in range(15):
        obs, *_ = seen.step(policy(obs))
    reflected.reset(4)
    raw = reflected.env.unwrapped
    raw.set_state(*reflect_state(seen.data.qpos, seen.data.qvel))
    mirror = seen.attribute_mirror
    a, b = seen.attributes(), reflected.attributes()
    assert np.abs(a[seen.attribute_names.index("yaw_rate")]) > 1e-3  # a turning moment: the test can fail
    np.testing.assert_allclose(apply(mirror, a), b, atol=1e-9)
    assert np.abs(apply(mirror, a) - a).max() > 1e-2
    assert make_env("gym:Walker2d-v5", {}).attribute_mirror is None  # declares no mirror


def test_the_twins_are_found_on_an_equivariant_policy_and_not_on_a_plain_one():
    env = make_env(ENV, {})
    obs = np.stack([env.reset(s) for s in range(8)])
    twin = find_twins(load_policy(STUDENT, env.action_low, env.action_high), obs, env.observation_mirror)
    assert twin is not None and [int(twin[n]) for n in range(512)] == [_half_swap(n) for n in range(512)]
    assert find_twins(load_policy("ant-bodyframe", env.action_low, env.action_high), obs, env.observation_mirror) is None


def test_the_mirrored_target_flips_what_the_reflection_flips():
    names = make_env(ENV, {}).attribute_names
    mirror = make_env(ENV, {}).attribute_mirror
    left = mirrored_target(Target(name="left", delta={"yaw_rate": 0.25, "speed": -0.1}), names, mirror)
    assert left.name == "left.mirrored" and left.delta == {"yaw_rate": -0.25, "speed": -0.1}
    joint = mirrored_target(Target(name="hip", delta={"qpos.hip_1": 0.2, "qpos.ankle_2": 0.1}), names, mirror)
    assert joint.delta == {"qpos.hip_4": -0.2, "qpos.ankle_3": 0.1}  # legs 1 <-> 4, 2 <-> 3; a hip's sign flips
    with pytest.raises(XNeuronError, match="does not say how its attributes mirror"):
        mirrored_target(left, names, None)


@pytest.fixture(scope="module")
def student_store(tmp_path_factory):
    store = Store(tmp_path_factory.mktemp("twins") / "student")
    rollout(store, RolloutConfig(env=ENV, episodes=2, steps=60), STUDENT)
    intervene(store, InterveneConfig(window=1, repeats=1))
    interpret(store)
    return store


def test_alternate_keeps_each_neuron_once_at_its_first_place():
    own, image = [(5, 1), (7, -1), (9, 1)], [(7, 1), (2, -1)]
    assert alternate(own, image) == [(5, 1), (7, 1), (2, -1), (9, 1)]  # 7 first comes as a twin, with its sign


def test_locate_with_twins_alternates_own_and_mirrored_twins(student_store):
    """The ranking is the target's own alternating with the twins of its mirror image's, each neuron once; a suite's
    twins row gets the same candidates; the CLI prints them."""
    right = Target(name="right", delta={"yaw_rate": -0.25})
    own = [c["index"] for c in locate(student_store, right, LocateConfig(top=12))["candidates"]]
    image = Target(name="right.mirrored", delta={"yaw_rate": 0.25})
    other = [_half_swap(c["index"]) for c in locate(student_store, image, LocateConfig(top=12))["candidates"]]
    expected = []
    for pair in zip(own, other):
        for j in pair:  # one at a time: a pair can be one neuron twice (own[k] the twin of other[k])
            if j not in expected:
                expected.append(j)
    twinned = right.model_copy(update={"name": "right.twins"})
    picks = [c["index"] for c in locate(student_store, twinned, LocateConfig(top=6, twins=True))["candidates"]]
    assert picks == expected[:6] and len(set(picks)) == 6
    assert set(picks) - set(own[:6])  # the twins add neurons the plain top 6 did not have: the test can fail
    rows = candidates(student_store, Method(name="X-neuron w=1 twins", twins=True), right, 6)
    assert [c.index for c in rows] == picks


def test_the_course_retune_of_a_twins_row_locates_with_twins(student_store):
    """The course re-tunes a twins row's commands on the twins ranking (it once used the plain one, so the twins
    and plain rows of a suite's course were the same), down ``tune.candidates`` of it."""
    right = Target(name="right", delta={"yaw_rate": -0.25})
    twinned = right.model_copy(update={"name": "right.twins"})
    picks = [c["index"] for c in locate(student_store, twinned, LocateConfig(top=5, twins=True))["candidates"]]
    plain = [c["index"] for c in locate(student_store, right, LocateConfig(top=5))["candidates"]]
    assert picks != plain  # the two rankings differ: the test can fail
    for method, expected in ((Method(name="X-neuron w=1 twins", twins=True), picks), (Method(name="X-neuron w=1"), plain)):
        located = course_located(student_store, right, method, CourseTune(start=50, candidates=5))
        assert located.name == ("right.twins.course" if method.twins else "right.course")
        got = [c["index"] for c in ranking(student_store, located.name, 5)["candidates"]]
        assert got == expected


def test_the_cli_locates_with_twins(student_store):
    proc = cli("locate", "--store", student_store.path, "--target", "turn_right_gentle", "--twins", "--json", check=True)
    shown = [c["index"] for c in json.loads(proc.stdout)["candidates"]]
    assert len(shown) == len(set(shown)) == 10
    refused = cli("locate", "--store", student_store.path, "--target", "turn_right_gentle", "--json")
    assert refused.returncode != 0 and "(twins: True stored, False now); pass --force" in refused.stderr
    plain = cli("locate", "--store", student_store.path, "--target", "turn_right_gentle", "--json", "--force", check=True)
    assert shown != [c["index"] for c in json.loads(plain.stdout)["candidates"]]


def test_twins_are_refused_where_there_are_none(tmp_path):
    store = Store(tmp_path / "plain")
    rollout(store, RolloutConfig(env=ENV, episodes=1, steps=20), "ant-bodyframe")
    intervene(store, InterveneConfig(window=1, repeats=1))
    interpret(store)
    with pytest.raises(XNeuronError, match="is not mirror-equivariant"):
        locate(store, Target(name="r", delta={"yaw_rate": -0.25}), LocateConfig(twins=True))
    with pytest.raises(ValueError, match="twins is an option of X-neuron rows"):
        Method(name="pd", kind="dissect", twins=True)
