"""Table I's parts: the body-frame Ant's observation, the course scorer, the graded commander, the heading PID."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import xneuron_cli.envs  # noqa: F401  (registers xneuron/AntBodyFrame-v0)
from xneuron_cli.config import InterveneConfig, RolloutConfig
from xneuron_cli.envs.mujoco.ant_bodyframe import rotation
from xneuron_cli.experiments.commanders import GradedCommander, HeadingPID, bearing_error
from xneuron_cli.experiments.course import passed_checkpoints


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])  # fmt: skip


def test_body_frame_observation_is_the_same_at_any_yaw():
    env = gym.make("xneuron/AntBodyFrame-v0").unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(40):  # a mid-gait body state, with velocities
        env.step(rng.uniform(-1, 1, 8))
    qpos, qvel = env.data.qpos.copy(), env.data.qvel.copy()
    seen = env._get_obs()
    assert seen.shape == (26,) and env.observation_space.shape == (26,)
    for yaw in (0.7, -2.0, math.pi):
        turned_q, turned_v = qpos.copy(), qvel.copy()
        spin = rotation(_yaw_quat(yaw))
        turned_q[3:7] = _qmul(_yaw_quat(yaw), qpos[3:7])
        turned_q[0:3], turned_v[0:3] = spin @ qpos[0:3], spin @ qvel[0:3]  # world-frame position and linear velocity turn too
        env.set_state(turned_q, turned_v)
        np.testing.assert_allclose(env._get_obs(), seen, atol=1e-12)
    # the Ant-v5 observation it replaces does see the yaw
    plain = gym.make("Ant-v5").unwrapped
    plain.reset(seed=0)
    plain.set_state(qpos, qvel)
    before = plain._get_obs().copy()
    turned_q[3:7] = _qmul(_yaw_quat(0.7), qpos[3:7])
    plain.set_state(turned_q, qvel)
    assert np.abs(plain._get_obs() - before).max() > 0.1


def test_the_forward_reward_is_along_the_heading_at_reset():
    env = gym.make("xneuron/AntBodyFrame-v0").unwrapped
    env.reset(seed=1)
    start = env._start_heading.copy()
    rng = np.random.default_rng(2)
    for _ in range(20):
        xy = env.data.qpos[:2].copy()
        _, _, _, _, info = env.step(rng.uniform(-1, 1, 8))
        assert info["forward_velocity"] == pytest.approx((env.data.qpos[:2] - xy) @ start / env.dt)
    assert info["reward_straight"] == 0.0  # the optional straight-walking bonus is off by default
    bonus = gym.make("xneuron/AntBodyFrame-v0", straight_weight=0.5).unwrapped
    bonus.reset(seed=1)
    assert 0 < bonus.step(np.zeros(8))[4]["reward_straight"] <= 0.5


def test_the_heading_cost_is_one_minus_the_cosine_of_the_turn_since_reset():
    env = gym.make("xneuron/AntBodyFrame-v0", heading_cost_weight=2.0).unwrapped
    env.reset(seed=3)
    qpos, qvel = env.data.qpos.copy(), env.data.qvel.copy()
    start = math.atan2(env._start_heading[1], env._start_heading[0])
    qpos[3:7] = _yaw_quat(start + 0.9)  # a level torso turned 0.9 rad from its heading at reset
    env.set_state(qpos, np.zeros_like(qvel))
    info = env.step(np.zeros(8))[4]
    yaw = math.atan2(*(rotation(env.data.qpos[3:7])[1::-1, 0]))
    assert info["reward_heading"] == pytest.approx(-2.0 * (1 - math.cos(yaw - start)), rel=1e-9)
    assert -2.0 * (1 - math.cos(0.8)) > info["reward_heading"] > -2.0 * (1 - math.cos(1.0))
    assert gym.make("xneuron/AntBodyFrame-v0").unwrapped.step(np.zeros(8))[4]["reward_heading"] == 0.0  # off by default


def test_the_course_scorer_counts_checkpoints_in_order():
    checkpoints = [(4.0, 0.0), (4.0, 4.0), (0.0, 4.0)]
    line = lambda a, b, n=41: np.linspace(a, b, n)  # noqa: E731  (steps of 0.1 m on these legs)
    square = np.concatenate([line((0, 0), (4, 0)), line((4, 0), (4, 4)), line((4, 4), (0, 4))])
    # within 0.5 m (strictly) 0.4 m before each corner: step 36 of each 41-point leg
    assert passed_checkpoints(square, checkpoints, 0.5) == [36, 41 + 36, 82 + 36]
    # passing the second checkpoint first does not count it: the first one has not been passed
    detour = np.concatenate([line((0, 0), (4, 4)), line((4, 4), (4, 0)), line((4, 0), (4, 4))])
    assert passed_checkpoints(detour, checkpoints, 0.5) == [41 + 36, 82 + 36]
    assert passed_checkpoints(line((0, 0), (3, 0)), checkpoints, 0.5) == []  # falls short of the first
    assert passed_checkpoints(line((0, 1.0), (8, 1.0)), checkpoints, 0.5) == []  # passes beside it, outside the radius
    assert passed_checkpoints(line((0, 1.0), (8, 1.0)), checkpoints, 1.2) == [17]  # x = 3.4: sqrt(0.6^2 + 1) < 1.2


def test_graded_commander_picks_the_turn_by_the_bearing_error():
    names = {"turn_left": "L", "turn_left_sharp": "LL", "turn_right": "R", "turn_right_sharp": "RR"}
    c = GradedCommander(names, threshold=0.15, sharp=0.6)
    assert (c.want(0.1), c.want(0.3), c.want(1.0), c.want(-0.3), c.want(-2.0)) == (None, "L", "LL", "R", "RR")
    only_left = GradedCommander({"turn_left": "L"})
    assert only_left.want(1.0) == "L" and only_left.want(-1.0) == "L"  # the long way round
    assert GradedCommander({}).want(1.0) is None
    assert bearing_error(np.zeros(2), 0.0, (0.0, 5.0)) == pytest.approx(math.pi / 2)
    # across the -pi/pi seam: the bearing just below -pi, the yaw 3 rad: a small left turn, not a full circle
    assert bearing_error(np.zeros(2), 3.0, (-1.0, -0.01)) == pytest.approx(math.atan2(-0.01, -1.0) - 3.0 + 2 * math.pi)


def test_graded_commander_holds_a_turn_at_most_max_hold_steps_then_rests():
    from xneuron_cli.commands.agent import CommandedAgent
    from xneuron_cli.commands.files import CommandsFile
    from xneuron_cli.policies import load_policy

    policy = load_policy("ant-bodyframe", -np.ones(8, np.float32), np.ones(8, np.float32))
    commands = CommandsFile(commands={"turn_left": {"key": "a", "sustained": True, "edits": [{"neuron": "0:1", "value": 1.0}]}})
    agent, c = CommandedAgent(policy, commands), GradedCommander({"turn_left": "turn_left"}, max_hold=30, rest=5)
    on = []
    for _ in range(80):  # the checkpoint far to the left all along
        c.step(agent, np.zeros(2), 0.0, (0.0, 100.0))
        on.append(agent.active is not None)
        agent.act(np.zeros(26, np.float32))
    runs = "".join("1" if x else "0" for x in on)
    assert runs.startswith("1" * 30 + "0" * 5 + "1")  # held 30, rested 5, turned again
    assert "1" * 31 not in runs
    late = GradedCommander({"turn_left": "turn_left"}, start=12)
    agent.cancel()
    first = []
    for _ in range(20):
        late.step(agent, np.zeros(2), 0.0, (0.0, 100.0))
        first.append(agent.active is not None)
    assert first == [False] * 12 + [True] * 8  # nothing before the tuned window's start, then at once


def test_heading_pid_follows_the_original_law_and_keeps_its_bound():
    pid = HeadingPID("0:1", 1, base=0.2, sign=-1, bound=5.0, kp=20.0, ki=0.01, kd=0.5)
    v1 = pid.update(0.1)  # u = -(2.0 + 0.001 + 0.05) = -2.051; value = 0.2 - 1 * u
    assert v1 == pytest.approx(0.2 + 2.051)
    v2 = pid.update(0.1)  # u = -(2.0 + 0.002 + 0.0)
    assert v2 == pytest.approx(0.2 + 2.002)
    assert pid.update(3.0) == pytest.approx(0.2 + 5.0)  # clipped to the bound
    pid.reset()
    assert (pid.total, pid.last) == (0.0, 0.0)


def test_heading_pid_closes_the_loop_on_a_real_run(tmp_path):
    """The PID, overwriting a turning neuron of the driving policy every step, brings its heading to a bearing 0.05 rad
    to the left and holds it there, where the policy alone keeps its lane's heading.

    Run on metadrive-like, whose trajectories are the same on every CPU (docs/results.md): on the walkers, which
    neuron turns them, and whether an overwrite held for 100 steps keeps them up, is a fresh draw on each CPU
    (Table I measures the PID there, over episodes). The neuron is found here from the store's own effects."""
    from xneuron_cli.method.interpret import interpret
    from xneuron_cli.method.intervene import intervene
    from xneuron_cli.method.rollout import rollout
    from xneuron_cli.sim.pair import open_from_store
    from xneuron_cli.store import Store

    store = Store(tmp_path / "drive")
    rollout(store, RolloutConfig(env="metadrive-like", episodes=1, steps=60, seed=0), "metadrive-like")
    intervene(store, InterveneConfig(window=1, repeats=4))
    interpret(store)
    roll = store.group("rollout")
    names = roll.attrs["attribute_names"]
    yaw, head = names.index("yaw_rate"), names.index("heading")
    effect = store.group("interpret")["effect"][:, yaw]
    base = np.nanmean(roll["activations"][0], axis=0).astype(np.float64)
    env, policy = open_from_store(store)

    def drive(control) -> list[float]:
        """30 steps from the same start with ``control(heading) -> overwrite value or None``; the headings."""
        obs, headings = env.reset(3), []
        for _ in range(10):
            obs, _, _, _ = env.step(policy.act(obs)[0])
        for _ in range(30):
            value = control(float(env.attributes()[head]))
            overwrite = np.full(policy.n_neurons, np.nan, np.float32)
            if value is not None:
                overwrite[n] = value
            obs, _, done, _ = env.step(policy.act(obs, None, overwrite)[0])
            assert not done
            headings.append(float(env.attributes()[head]))
        return headings

    try:
        n = int(np.argmax(np.abs(effect)))  # the neuron that turns it most; sign: its overwrite above the mean turns left
        sign = 1 if effect[n] > 0 else -1
        alone = drive(lambda h: None)
        goal = alone[0] + 0.05
        pid = HeadingPID(f"n{n}", n, float(base[n]), sign, bound=10.0, kp=50.0, ki=5.0)  # the overwrite the policy's pull back needs
        steered = drive(lambda h: pid.update(h - goal))
    finally:
        env.close()
    late = lambda hs: abs(np.mean(hs[-10:]) - goal)  # noqa: E731
    assert late(alone) > 0.04 and late(steered) < 0.5 * late(alone), (late(steered), late(alone))
