"""The metadrive-like driving env: determinism, exact branching, sign conventions, costs, bundled policy."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

from pathlib import Path

import numpy as np
import pytest

from xneuron_cli.envs.driving import ATTRIBUTES, OBS_SIZE, make_env

POLICY = Path(__file__).resolve().parents[1] / "xneuron_cli" / "policies" / "data" / "metadrive-like.zip"


def lane_keeping(env, throttle: float) -> np.ndarray:
    """A proportional lane-keeping controller on the attributes (steer back to the centre, left-positive)."""
    _, _, _, heading, _, offset = env.attributes()
    steer = -(0.5 * offset + 1.5 * heading) / env.config["steering_range"][1]
    return np.array([throttle, np.clip(steer, -1.0, 1.0)], dtype=np.float32)


def trajectory(env, actions) -> list[tuple]:
    out = []
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        out.append((obs.tobytes(), reward, terminated, truncated, sorted(info.items()), env.attributes().tobytes()))
    return out


def random_actions(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [np.array([rng.uniform(0.0, 0.6), rng.normal(0.0, 0.05)], dtype=np.float32) for _ in range(n)]


def test_spaces_and_attributes_shape():
    env = make_env(density=1)
    obs, info = env.reset(seed=0)
    assert obs.shape == (OBS_SIZE,) and obs.dtype == np.float32
    assert env.action_space.shape == (2,) and env.action_space.dtype == np.float32
    assert env.attributes().shape == (len(ATTRIBUTES),) and env.attributes().dtype == np.float64
    assert {"cost", "crashes", "off_road", "success", "total_cost"} <= set(info)


def test_reset_with_seed_is_deterministic():
    actions = random_actions(60)
    runs = []
    for _ in range(2):
        env = make_env(density=3, obstacles=2)
        env.reset(seed=7)
        runs.append(trajectory(env, actions))
    assert runs[0] == runs[1]


def trajectory_digest() -> str:
    env = make_env(density=3, obstacles=2)
    env.reset(seed=11)
    return hashlib.sha256(repr(trajectory(env, random_actions(60))).encode()).hexdigest()


def test_same_trajectory_in_another_process():
    code = "from tests.test_driving_env import trajectory_digest; print(trajectory_digest())"
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    root = Path(__file__).resolve().parents[1]
    other = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True, check=True)
    assert other.stdout.strip() == trajectory_digest()


def test_get_state_set_state_is_bit_exact_and_reusable():
    env = make_env(density=4, obstacles=2)
    env.reset(seed=3)
    trajectory(env, random_actions(40, seed=1))
    snapshot = env.get_state()
    actions = random_actions(60, seed=2)
    reference = trajectory(env, actions)
    for _ in range(2):  # the same snapshot, twice: each branch independent
        env.set_state(snapshot)
        assert trajectory(env, actions) == reference
    env.set_state(snapshot)
    assert trajectory(env, random_actions(60, seed=9)) != reference


def test_steering_left_gives_positive_yaw_rate_and_heading():
    env = make_env(density=0, ego_lane=1, ego_speed=(15.0, 15.0))
    env.reset(seed=0)
    offset0 = env.attributes()[5]
    for _ in range(4):
        env.step(np.array([0.0, 0.5], dtype=np.float32))
        _, _, steering, heading, yaw_rate, offset = env.attributes()
        assert steering > 0 and yaw_rate > 0
    assert heading > 0 and offset > offset0
    for _ in range(10):
        _, _, _, _, info = env.step(np.array([0.0, 0.0], dtype=np.float32))
    assert info["lane"] == 0 and info["lane_changes"] == 1  # lane 0 is the leftmost
    env.step(np.array([0.0, -1.0], dtype=np.float32))
    assert env.attributes()[2] < 0 and env.attributes()[4] < 0


def push(env, steps: int) -> list[dict]:
    infos = []
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(lane_keeping(env, throttle=1.0))
        assert not terminated and not truncated  # collisions do not end the episode
        infos.append(info)
    return infos


def test_collision_counted_once_per_object_and_episode_goes_on():
    env = make_env(density=0, ego_lane=1, ego_speed=(15.0, 15.0))
    env.reset(seed=0)
    first = env.place_obstacle(25.0)
    infos = push(env, 40)  # keeps pressing into the obstacle long after the first contact
    assert sum(i["cost"] for i in infos) == 1.0
    assert infos[-1]["crashes"] == 1 and infos[-1]["total_cost"] == 1.0
    assert env.attributes()[0] < 2.0  # held up by it, not driving through
    assert not env.vehicle.crashed  # highway-env would have frozen it
    env.road.objects.remove(first)
    env.place_obstacle(20.0)
    infos = push(env, 40)  # the ego drives on and hits the next one: a second collision
    assert sum(i["cost"] for i in infos) == 1.0 and infos[-1]["crashes"] == 2


def test_off_road_ends_the_episode_with_cost():
    env = make_env(density=0, ego_lane=0)
    env.reset(seed=0)
    for _ in range(100):
        _, reward, terminated, truncated, info = env.step(np.array([0.2, 1.0], dtype=np.float32))
        if terminated or truncated:
            break
    assert terminated and info["off_road"] and not info["success"]
    assert info["cost"] >= 1.0 and info["total_cost"] >= 1.0 and reward < 0


def test_destination_ends_the_episode_with_success():
    env = make_env(density=0, length=120.0, ego_lane=1)
    env.reset(seed=0)
    for _ in range(200):
        _, _, terminated, truncated, info = env.step(lane_keeping(env, throttle=0.6))
        if terminated or truncated:
            break
    assert terminated and info["success"] and not info["off_road"] and info["total_cost"] == 0.0


def test_max_steps_truncates():
    env = make_env(density=0, max_steps=5)
    env.reset(seed=0)
    flags = [env.step(np.zeros(2, dtype=np.float32))[2:4] for _ in range(5)]
    assert flags[-1] == (False, True) and all(f == (False, False) for f in flags[:-1])


def test_rgb_array_renders_headless():
    env = make_env(density=1, obstacles=1, render_mode="rgb_array")
    env.reset(seed=0)
    env.step(np.zeros(2, dtype=np.float32))
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 0
    env.close()


@pytest.mark.skipif(not POLICY.exists(), reason="bundled policy not built")
def test_bundled_policy_reaches_the_destination():
    from xneuron_cli.training.driver import evaluate

    result = evaluate(POLICY, density=0, seeds=range(1000, 1010))
    assert result["success_rate"] >= 0.8, result


def test_waiting_behind_an_obstacle_earns_no_speed_reward():
    """Behind a moving leader the speed band is capped (following is fine); a static obstacle caps nothing."""
    env = make_env(density=0, ego_lane=1, ego_speed=(0.0, 0.0))
    env.reset(seed=0)
    env.place_obstacle(12.0)  # closer than the 10 m following gap: the old cap made standing still score 1
    rewards = [env.step(np.array([0.0, 0.0], dtype=np.float32))[1] for _ in range(5)]
    assert env.attributes()[0] < 0.5  # still standing behind it
    assert max(rewards) < 0.05  # speed score ~0: standing still is no longer rewarded as safe following


@pytest.mark.parametrize(
    "kwargs, met",
    [
        ({}, "off_road"),  # the locating suites' road
        ({"ego_speed": (39.0, 39.9), "length": 40.0}, "success"),  # the destination; the ego's speed cap
        ({"max_steps": 9}, "truncated"),
    ],
)
def test_empty_road_branches_step_as_arrays_bit_for_bit(kwargs, met):
    """On the empty road ``step_many`` steps the branches as arrays; each row is the one env's step, to the bit,
    through leaving the road, reaching the destination, the time limit and the ego's speed cap."""
    from xneuron_cli.envs import make_env as make_xneuron_env

    env = make_xneuron_env("metadrive-like", kwargs)
    rng = np.random.default_rng(3)
    states = []
    for seed in range(4):
        env.reset(seed)
        for _ in range(3):
            env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        states.append(env.snapshot())
    rows = np.repeat(np.arange(4), 8)  # 8 branches from each state
    env.restore_many([states[s] for s in rows])
    actions = rng.uniform(-1.5, 1.5, (25, len(rows), 2)).astype(np.float32)  # beyond [-1, 1]: clipped
    actions[:, ::8, 1] = 1.0  # one branch per state steers hard left off the road
    batched, live = [], np.arange(len(rows))
    for k in range(25):
        obs, done, attributes, failed = env.step_many(live, actions[k, live])
        batched.append({int(b): (obs[i].tobytes(), done[i], attributes[i].tobytes(), failed[i]) for i, b in enumerate(live)})
        live = live[~done]
        if not live.size:
            break
    seen = dict.fromkeys(["off_road", "success", "truncated", "speed_cap"], 0)
    for b, state in enumerate(rows):
        env.restore(states[state])
        for k, step in enumerate(batched):
            if b not in step:
                break
            obs, _, done, info = env.step(actions[k, b])
            assert step[b] == (obs.tobytes(), done, env.attributes().tobytes(), env.failed(info)), (b, k)
            seen["off_road"] += info["off_road"]
            seen["success"] += info["success"]
            seen["truncated"] += done and not (info["off_road"] or info["success"])
            seen["speed_cap"] += info["speed"] == env.env.vehicle.MAX_SPEED
    assert seen[met] > 0 and (met != "success" or seen["speed_cap"] > 0), seen  # the edge case was met
    with pytest.raises(ValueError, match="finite"):
        env.restore_many(states)
        env.step_many(np.arange(4), np.full((4, 2), np.nan, np.float32))
