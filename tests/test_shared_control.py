"""Shared control experiments: the scripted commanders, set-mode edits, `drive` (Fig. 3) and `course` (Table I).

Real envs and bundled policies throughout. The edit values below were measured with the pipeline on this
repository's policies and are only inputs here:

    xneuron rollout --env metadrive-like --policy metadrive-like --episodes 4 --steps 120 --seed 0 --store S
    xneuron intervene --store S --window 1 --repeats 4; xneuron interpret --store S
    xneuron edit --store S --target examples/targets/{turn_left,turn_right,accelerate,decelerate}.yaml

and the same with `--env gym:Ant-v5 --policy ant-forward --steps 200` and the locomotion_turn_* targets.
"""

from __future__ import annotations

import io
import math
import zipfile

import numpy as np
import pytest
import torch

from xneuron_cli.commands.agent import CommandedAgent
from xneuron_cli.commands.files import CommandsFile, load_commands
from xneuron_cli.baselines.dissect import dissect, matches
from xneuron_cli.envs import make_env
from xneuron_cli.errors import XNeuronError
from xneuron_cli.policies import load_policy
from xneuron_cli.method.rollout import episode_seed, rollout
from xneuron_cli.config import CourseRun, DEFAULT_CHECKPOINTS, DissectConfig, DriveRun, RolloutConfig
from xneuron_cli.experiments.commanders import DrivingCommander, travel_heading
from xneuron_cli.experiments.control import dissection_commands
from xneuron_cli.experiments.course import course, course_episode
from xneuron_cli.experiments.shared_control import drive
from xneuron_cli.store import Store
from xneuron_cli.sim.units import Runtime

POLICY_ZIP = "xneuron_cli/policies/data/metadrive-like.zip"


def commands(env: str, edits: dict[str, tuple[str, float, str]]) -> CommandsFile:
    return CommandsFile(
        env=env,
        commands={
            name: {"key": key, "edits": [{"neuron": n, "value": v, "mode": mode}]}
            for (name, (n, v, mode)), key in zip(edits.items(), ("left", "right", "up", "down"))
        },
    )


XN_DRIVE = commands(
    "metadrive-like",
    {
        "turn_left": ("0:87", 7.634, "add"),
        "turn_right": ("0:40", 5.777, "add"),
        "accelerate": ("1:108", 18.67, "add"),
        "decelerate": ("0:19", 7.786, "add"),
    },
)
PD_DRIVE = commands(  # Policy Dissection's matched neurons of the same store, set to their mean -/+ 3 std
    "metadrive-like",
    {
        "turn_left": ("0:14", -0.2865, "set"),
        "turn_right": ("0:14", 0.3647, "set"),
        "accelerate": ("0:119", -0.1946, "set"),
        "decelerate": ("0:119", 0.0483, "set"),
    },
)
XN_ANT = commands("gym:Ant-v5", {"locomotion_turn_left": ("1:49", 7.299, "add"), "locomotion_turn_right": ("1:123", 1.532, "add")})


@pytest.fixture(scope="module")
def road():
    env = make_env("metadrive-like", {"ego_lane": 1, "ego_speed": (20.0, 20.0)})
    yield env, load_policy("metadrive-like", env.action_low, env.action_high)
    env.close()


@pytest.fixture(scope="module")
def ant():
    env = make_env("gym:Ant-v5", {})
    yield env, load_policy("ant-forward", env.action_low, env.action_high)
    env.close()


# ------------------------------------------------------------------------------------------ set mode
def hand_forward(obs: np.ndarray, set0: dict[int, float], add1: dict[int, float]) -> np.ndarray:
    """The bundled PPO actor computed from its zip's weights in numpy, with layer-0 neurons set and layer-1 added."""
    with zipfile.ZipFile(POLICY_ZIP) as z:
        sd = torch.load(io.BytesIO(z.read("policy.pth")), map_location="cpu", weights_only=True)
    w = {k: v.double().numpy() for k, v in sd.items()}
    h0 = np.tanh(w["mlp_extractor.policy_net.0.weight"] @ obs + w["mlp_extractor.policy_net.0.bias"])
    for k, v in set0.items():
        h0[k] = v
    h1 = np.tanh(w["mlp_extractor.policy_net.2.weight"] @ h0 + w["mlp_extractor.policy_net.2.bias"])
    for k, v in add1.items():
        h1[k] += v
    return np.clip(w["action_net.weight"] @ h1 + w["action_net.bias"], -1.0, 1.0)


def test_set_edit_overwrites_the_activation(road):
    env, policy = road
    cmds = CommandsFile(
        commands={"mix": {"key": "a", "hold": 2, "edits": [{"neuron": "0:14", "value": 0.9, "mode": "set"}, {"neuron": "1:5", "value": 1.5}]}}
    )
    agent = CommandedAgent(policy, cmds)
    obs = env.reset(0)
    assert agent.neurons == ["0:14=", "1:5"]
    assert np.isnan(agent.last_edits[0]) and agent.last_edits[1] == 0.0  # off: nothing written, nothing added
    agent.trigger("mix")
    action = agent.act(obs)
    np.testing.assert_allclose(action, hand_forward(obs.astype(np.float64), {14: 0.9}, {5: 1.5}), atol=1e-5)
    _, acts = policy.act(obs, agent.offsets["mix"], agent.overwrites["mix"])
    assert acts[14] == np.float32(0.9)
    assert np.abs(action - policy.act(obs)[0]).max() > 1e-3  # the edit changed the action
    np.testing.assert_array_equal(agent.last_edits, np.float32([0.9, 1.5]))
    agent.act(obs)
    agent.act(obs)  # hold 2 is over
    assert agent.applied is None and np.isnan(agent.last_edits[0])
    np.testing.assert_array_equal(agent.act(obs), policy.act(obs)[0])


def test_commands_file_mode(tmp_path):
    plain = tmp_path / "plain.yaml"
    plain.write_text("commands:\n  go: {key: a, edits: [{neuron: '0:1', value: 2.0}]}\n")
    assert load_commands(plain).commands["go"].edits[0].mode == "add"  # files without mode keep meaning add
    twice = tmp_path / "twice.yaml"
    twice.write_text("commands:\n  go: {key: a, edits: [{neuron: '0:1', value: 2.0, mode: set}, {neuron: '0:1', value: 1.0}]}\n")
    with pytest.raises(XNeuronError, match="0:1 has a set edit and another edit") as err:
        load_commands(twice)
    assert "\n" not in str(err.value)
    bad = tmp_path / "bad.yaml"
    bad.write_text("commands:\n  go: {key: a, edits: [{neuron: '0:1', value: 2.0, mode: replace}]}\n")
    with pytest.raises(XNeuronError, match="'add' or 'set'"):
        load_commands(bad)


# ------------------------------------------------------------------------------------------ commander
def test_commander_changes_lane_round_an_obstacle(road):
    env, policy = road
    for ego_lane, expected, new_lane in ((1, "turn_left", 0), (0, "turn_right", 1)):
        env.env.configure({"ego_lane": ego_lane})
        obs = env.reset(3)
        raw = env.env
        raw.place_obstacle(45.0)
        commander, agent = DrivingCommander(XN_DRIVE.commands), CommandedAgent(policy, XN_DRIVE)
        assert commander(env.road()) == expected  # lane 0 has no lane to its left: the commander goes right
        given = []
        for _ in range(60):
            name = commander(env.road())
            given.append(name)
            agent.trigger(name, 1) if name else agent.cancel()
            obs, _, done, info = env.step(agent.act(obs))
            assert not done
        assert env.road().lane == new_lane and info["total_cost"] == 0.0  # passed it in the next lane
        done_at = next(k for k, name in enumerate(given) if name != expected)
        assert done_at > 3 and expected not in given[done_at:]  # one closed-loop change, then no more turning
    env.env.configure({"ego_lane": 1})


def test_commander_decelerates_when_no_lane_is_free(road):
    env, _ = road
    env.reset(3)
    raw = env.env
    for lane in (0, 1, 2):
        raw.place_obstacle(150.0, lane)
    commander = DrivingCommander(XN_DRIVE.commands)
    assert commander(env.road()) is None  # far enough to stop behind: nothing to do yet
    for lane in (0, 1, 2):
        raw.place_obstacle(40.0, lane)
    assert commander(env.road()) == "decelerate"
    assert DrivingCommander(["turn_left", "turn_right"])(env.road()) is None  # a method without the command never gets it


# ------------------------------------------------------------------------------------------ drive
def test_drive_rows_are_filled_and_repeat(road):
    _, policy = road
    methods = {"original": None, "X-neuron": XN_DRIVE}
    rows = drive(policy, methods, DriveRun(densities=[0, 6], obstacles=2, episodes=2, seed=0, max_steps=120))
    keys = {"density", "method", "episodes", "successes", "success_rate", "total_cost", "time_s", "reward", "commands", "command_steps", "per_episode"}
    assert [(r["density"], r["method"]) for r in rows] == [(0, "original"), (0, "X-neuron"), (6, "original"), (6, "X-neuron")]
    for r in rows:
        assert set(r) == keys and r["episodes"] == len(r["per_episode"]) == 2
        assert r["successes"] == 0 and r["time_s"] is None  # 120 steps cannot cover 1000 m: no time to destination
        assert r["reward"] == pytest.approx(np.mean([e["reward"] for e in r["per_episode"]]))
        assert all(e["steps"] == 120 for e in r["per_episode"])
    assert all(r["commands"] == r["command_steps"] == 0 for r in rows if r["method"] == "original")
    assert drive(policy, methods, DriveRun(densities=[0, 6], obstacles=2, episodes=2, seed=0, max_steps=120)) == rows
    # two processes, one density each (the denser submitted first), give the same rows in the same order
    assert drive("metadrive-like", methods, DriveRun(densities=[0, 6], obstacles=2, episodes=2, seed=0, max_steps=120), workers=2) == rows


def test_each_method_drives_with_its_own_edits(road):
    """An episode with commands differs from the original's on the same seed; one without is the same."""
    _, policy = road
    rows = drive(policy, {"original": None, "PD": PD_DRIVE, "XN": XN_DRIVE}, DriveRun(densities=[2], obstacles=2, episodes=3, max_steps=60))
    original = rows[0]["per_episode"]
    commanded = 0
    for row in rows[1:]:
        for plain, ep in zip(original, row["per_episode"]):
            assert ep["seed"] == plain["seed"]
            assert (ep["reward"] != plain["reward"]) == (ep["commands"] > 0)
            commanded += ep["commands"] > 0
    assert commanded >= 2


def test_original_is_the_plain_policy(road):
    """The original method's episode is the policy alone, step for step (no edit ever reaches it)."""
    _, policy = road
    row = drive(policy, {"original": None}, DriveRun(densities=[1], obstacles=2, episodes=1, seed=5, max_steps=80))[0]
    env = make_env("metadrive-like", {"density": 1, "obstacles": 2, "max_steps": 80})
    obs, total = env.reset(episode_seed(5, 0)), 0.0
    for _ in range(80):
        obs, r, _, _ = env.step(policy.act(obs)[0])
        total += r
    env.close()
    assert row["per_episode"][0]["reward"] == total


def test_drive_refuses_bad_methods(road):
    _, policy = road
    with pytest.raises(XNeuronError, match="CommandsFile"):
        drive(policy, {"X-neuron": "runs/commands.yaml"}, DriveRun(densities=[0], episodes=1, max_steps=5))
    with pytest.raises(XNeuronError, match="made for env gym:Ant-v5"):
        drive(policy, {"X-neuron": XN_ANT}, DriveRun(densities=[0], episodes=1, max_steps=5))
    with pytest.raises(XNeuronError, match="densities must be traffic levels 0..6"):
        drive(policy, {"original": None}, DriveRun(densities=[7], episodes=1, max_steps=5))


def test_dissection_commands_set_the_matched_neurons(road, tmp_path):
    store = Store(tmp_path / "run", create=True)
    rollout(store, RolloutConfig(env="metadrive-like", episodes=2, steps=40, seed=0), "metadrive-like", Runtime(workers=1))
    with pytest.raises(XNeuronError, match="no dissect step"):
        dissection_commands(store)
    dissect(store, DissectConfig(window=16))
    cmds = dissection_commands(store, stds=2.0)
    acts = store.group("rollout")["activations"][:].reshape(-1, road[1].n_neurons)
    matched = {m["attribute"]: m for m in matches(store)["matches"]}
    for name, attribute, direction in (("turn_left", "yaw_rate", 1), ("decelerate", "acceleration", -1)):
        (edit,) = cmds.commands[name].edits
        m = matched[attribute]
        h = acts[:, m["index"]]
        assert edit.mode == "set" and edit.neuron == m["neuron"]
        assert edit.value == pytest.approx(h.mean() + direction * m["sign"] * 2.0 * h.std(), rel=1e-6)
    assert cmds.policy_fingerprint == road[1].fingerprint and cmds.env == "metadrive-like"


# ------------------------------------------------------------------------------------------ course
def first_reached(path: np.ndarray, checkpoints: list[tuple[float, float]], radius: float) -> list[int]:
    """The steps at which each checkpoint, in order, is first within ``radius`` (an independent count)."""
    out, k = [], 0
    for t in range(1, len(path)):
        if k < len(checkpoints) and math.dist(path[t], checkpoints[k]) < radius:
            out.append(t)
            k += 1
    return out


def test_course_counts_checkpoints_when_reached(ant):
    env, policy = ant
    checkpoints = [(0.6, 0.0), (1.4, 0.0), (2.2, 1.5)]
    for agent in (None, CommandedAgent(policy, XN_ANT)):
        ep = course_episode(env, policy, agent, episode_seed(0, 2), CourseRun(checkpoints=checkpoints, radius=0.5, max_steps=150))
        assert ep["reached_at"] == first_reached(ep["path"], checkpoints, 0.5)
        assert ep["checkpoints"] == len(ep["reached_at"]) >= 1 and ep["steps"] == len(ep["path"]) - 1
        assert ep["distance"] == pytest.approx(np.linalg.norm(np.diff(ep["path"], axis=0), axis=1).sum())
        assert (ep["commands"] > 0) == (agent is not None)  # the third checkpoint is 60 deg left of the first two
        assert ep["command_steps"] <= 10 * ep["commands"]  # one command is one hold


def test_course_rows(ant, tmp_path):
    _, policy = ant
    run = CourseRun(checkpoints=[(1.0, 0.0), (1.5, 1.0)], episodes=2, max_steps=120)
    rows = course(policy, {"original": None, "X-neuron": XN_ANT}, run)
    assert [r["method"] for r in rows] == ["original", "X-neuron"]
    for r in rows:
        assert r["episodes"] == len(r["per_episode"]) == 2 and r["checkpoints_total"] == 2
        assert r["checkpoints"] == np.mean([e["checkpoints"] for e in r["per_episode"]])
        assert r["success_rate"] == np.mean([e["checkpoints"] == 2 for e in r["per_episode"]])
        assert r["falls"] == sum(e["fell"] for e in r["per_episode"]) and r["distance"] > 0
    assert rows[0]["commands"] == 0
    # two processes, the video first, give the same rows in the same order, and the film
    video = tmp_path / "course.mp4"
    again = course("ant-forward", {"original": None, "X-neuron": XN_ANT}, run, video=("X-neuron", video), workers=2)
    assert [{k: v for k, v in r.items() if k != "paths"} for r in again] == [{k: v for k, v in r.items() if k != "paths"} for r in rows]
    for r, a in zip(rows, again):
        assert all(np.array_equal(p, q) for p, q in zip(r["paths"], a["paths"], strict=True))
    assert video.stat().st_size > 10_000


def test_default_course_is_not_passed_by_the_walker_alone(ant):
    _, policy = ant
    row = course(policy, {"original": None}, CourseRun(checkpoints=DEFAULT_CHECKPOINTS, episodes=3))[0]
    assert row["success_rate"] == 0.0 and row["checkpoints"] < len(DEFAULT_CHECKPOINTS)


def test_course_refuses_bad_input(ant):
    _, policy = ant
    for bad in ([], [(1.0, "x")], [(1.0, 2.0, 3.0)]):
        with pytest.raises(XNeuronError, match="non-empty list of finite"):
            course(policy, {"original": None}, CourseRun(checkpoints=bad, episodes=1))
    with pytest.raises(XNeuronError, match="no turn_left or turn_right"):
        course(policy, {"X": commands("gym:Ant-v5", {"jump": ("0:1", 1.0, "add")})}, CourseRun(episodes=1, max_steps=5))


def test_the_course_commander_steers_by_the_direction_of_travel_not_the_torso_yaw(ant):
    """ant-forward walks with its torso turned from where it goes: the heading is the last second's travel."""
    env, policy = ant
    obs = env.reset(3)
    path = [position_of(env)]
    for _ in range(120):
        obs, _, _, _ = env.step(policy.act(obs)[0])
        path.append(position_of(env))
    (x0, y0), (x1, y1) = path[-21], path[-1]
    assert travel_heading(path, env) == pytest.approx(math.atan2(y1 - y0, x1 - x0))
    gap = (travel_heading(path, env) - env.root_yaw() + math.pi) % (2 * math.pi) - math.pi
    assert abs(gap) > 0.1  # the torso's yaw says something else here
    assert travel_heading(path[:5], env) == env.root_yaw()  # before a second of walking: the yaw
    still = [np.zeros(2)] * 30
    assert travel_heading(still, env) == env.root_yaw()  # not moving: the yaw


def position_of(env) -> np.ndarray:
    return np.array(env.env.data.qpos[:2], np.float64)
