"""The body-frame Ant's mirror symmetry and the mirror-equivariant actor built on it (``training/mirror.py``)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import xneuron_cli.envs  # noqa: F401  (registers xneuron/AntBodyFrame-v0)
from xneuron_cli.envs.mujoco.ant_bodyframe import MIRROR_ACTION, MIRROR_OBSERVATION
from xneuron_cli.errors import XNeuronError
from xneuron_cli.policies import load_policy
from xneuron_cli.training.locomotion import build_model, save_actor, train
from xneuron_cli.training.mirror import apply, check_mirror, hidden_mirror

ENV = "gym:xneuron/AntBodyFrame-v0"
#: joints in qpos order (hip_1, ankle_1, ... ankle_4) -> (source joint, sign) of the reflected body, written from the
#: XML by hand: legs 1 <-> 4 and 2 <-> 3, a hip's axis (0 0 1) reflects to (0 0 -1), an ankle's to the other leg's.
JOINTS = ((6, -1), (7, 1), (4, -1), (5, 1), (2, -1), (3, 1), (0, -1), (1, 1))


def reflect_state(qpos: np.ndarray, qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The MuJoCo state reflected in the world's x-z plane (y -> -y): a point's y flips, a quaternion (w, x, y, z)
    becomes (w, -x, y, -z), an angular velocity (axial) keeps only its y."""
    q, v = qpos.copy(), qvel.copy()
    q[1] = -qpos[1]
    q[3:7] = qpos[3] * np.array([1, 0, 0, 0]) + np.array([0, -qpos[4], qpos[5], -qpos[6]])
    q[7:15] = [s * qpos[7 + j] for j, s in JOINTS]
    v[1], v[3], v[5] = -qvel[1], -qvel[3], -qvel[5]
    v[6:14] = [s * qvel[6 + j] for j, s in JOINTS]
    return q, v


def test_the_declared_mirror_is_the_bodys_reflection_in_the_simulator():
    """Reflect a state, step it with the reflected action: the observation is the reflected one, step after step."""
    check_mirror(MIRROR_OBSERVATION, 26)
    check_mirror(MIRROR_ACTION, 8)
    seen, reflected = gym.make(ENV[4:]).unwrapped, gym.make(ENV[4:]).unwrapped
    seen.reset(seed=1)
    reflected.reset(seed=2)
    reflected.set_state(*reflect_state(seen.data.qpos, seen.data.qvel))
    rng = np.random.default_rng(0)
    np.testing.assert_allclose(apply(MIRROR_OBSERVATION, seen._get_obs()), reflected._get_obs(), atol=1e-12)
    for _ in range(20):
        action = rng.uniform(-1, 1, 8)
        obs, *_ = seen.step(action)
        other, *_ = reflected.step(apply(MIRROR_ACTION, action))
        np.testing.assert_allclose(apply(MIRROR_OBSERVATION, obs), other, atol=1e-7)
    wrong = (MIRROR_ACTION[0], tuple(-s for s in MIRROR_ACTION[1]))  # the hips' signs are what make it a reflection
    obs, *_ = seen.step(np.full(8, 0.5))
    other, *_ = reflected.step(apply(wrong, np.full(8, 0.5)))
    assert np.abs(apply(MIRROR_OBSERVATION, obs) - other).max() > 1e-3


def test_a_mirror_must_be_a_reflection():
    with pytest.raises(ValueError, match="own inverse"):
        check_mirror(((1, 2, 0), (1.0, 1.0, 1.0)), 3)
    with pytest.raises(ValueError, match="permutation"):
        check_mirror(((0, 0), (1.0, 1.0)), 2)


def _mirrored_pairs(policy, rng) -> tuple[np.ndarray, ...]:
    x = rng.normal(size=(64, 26)).astype(np.float32)
    a, h = policy.act(x)
    am, hm = policy.act(apply(MIRROR_OBSERVATION, x))
    half = policy.layer_sizes[0]
    swapped = np.concatenate([apply(hidden_mirror(half), h[:, :half]), apply(hidden_mirror(half), h[:, half:])], axis=1)
    return a, am, h, hm, swapped


def test_the_equivariant_actor_mirrors_its_action_and_swaps_its_twin_neurons(tmp_path):
    """Mirrored observation -> mirrored action, and units i and i + 128 of each layer trade activations; the saved
    actor is a plain MLP that xneuron loads, with the same property. A plain actor has it not."""
    model = build_model("sac", ENV, {}, seed=0, steps=1000, mirror=True)
    actor = model.policy.actor
    torch.manual_seed(0)
    with torch.no_grad():
        for p in actor.parameters():  # another point of the constrained space than the initial one
            p.add_(0.3 * torch.randn_like(p))
    save_actor(model, tmp_path / "mirror.zip")
    policy = load_policy(str(tmp_path / "mirror.zip"), -np.ones(8), np.ones(8))
    assert policy.layer_sizes == [256, 256]
    a, am, h, hm, swapped = _mirrored_pairs(policy, np.random.default_rng(1))
    np.testing.assert_allclose(apply(MIRROR_ACTION, a), am, atol=1e-5)
    np.testing.assert_allclose(swapped, hm, atol=1e-5)
    assert np.abs(a).mean() > 0.05 and np.abs(h[:, :128] - h[:, 128:256]).max() > 0.1  # not trivially zero or tied
    with torch.no_grad():  # the SB3 actor the training uses gives the same actions as the saved file
        x = torch.as_tensor(np.random.default_rng(2).normal(size=(8, 26)), dtype=torch.float32)
        np.testing.assert_allclose(actor(x, deterministic=True).numpy(), policy.act(x.numpy())[0], atol=1e-6)
    plain = build_model("sac", ENV, {}, seed=0, steps=1000)
    save_actor(plain, tmp_path / "plain.zip")
    a, am, *_ = _mirrored_pairs(load_policy(str(tmp_path / "plain.zip"), -np.ones(8), np.ones(8)), np.random.default_rng(1))
    assert np.abs(apply(MIRROR_ACTION, a) - am).max() > 1e-2


def test_the_replay_buffer_holds_each_transition_and_its_mirror():
    model = build_model("sac", ENV, {}, seed=0, steps=1000, mirror=True)
    buffer = model.replay_buffer
    obs, next_obs = np.arange(26, dtype=np.float32)[None], np.arange(26, 52, dtype=np.float32)[None]
    action = np.linspace(-0.8, 0.8, 8, dtype=np.float32)[None]
    buffer.add(obs, next_obs, action, np.array([1.5]), np.array([False]), [{}])
    assert buffer.pos == 2
    np.testing.assert_array_equal(buffer.observations[1, 0], apply(MIRROR_OBSERVATION, obs[0]))
    np.testing.assert_array_equal(buffer.next_observations[1, 0], apply(MIRROR_OBSERVATION, next_obs[0]))
    np.testing.assert_array_equal(buffer.actions[1, 0], apply(MIRROR_ACTION, action[0]))
    assert buffer.rewards[1, 0] == buffer.rewards[0, 0] == 1.5


def test_symmetry_by_training_is_a_plain_actor_on_the_mirrored_buffer():
    """``mirror_buffer``: the replay buffer holds each transition and its mirror, the actor is SB3's own (untied)."""
    from stable_baselines3.sac.policies import SACPolicy

    from xneuron_cli.training.mirror import MirrorReplayBuffer

    model = build_model("sac", ENV, {}, seed=0, steps=1000, mirror_buffer=True)
    assert type(model.policy) is SACPolicy and isinstance(model.replay_buffer, MirrorReplayBuffer)
    assert model.replay_buffer.buffer_size == 2000
    with pytest.raises(XNeuronError, match="mirror_buffer needs algo=sac"):
        build_model("ppo", ENV, {}, seed=0, steps=1000, mirror_buffer=True)


def test_mirror_needs_an_env_that_declares_one_and_sac():
    with pytest.raises(XNeuronError, match="declares no mirror symmetry"):
        build_model("sac", "gym:Walker2d-v5", {}, seed=0, steps=1000, mirror=True)
    with pytest.raises(XNeuronError, match="mirror needs algo=sac"):
        build_model("ppo", ENV, {}, seed=0, steps=1000, mirror=True)


@pytest.mark.slow
def test_a_short_mirror_run_trains_saves_and_resumes(tmp_path):
    out = tmp_path / "m.zip"
    report = train(ENV, "sac", 400, out, eval_every=400, eval_episodes=1, final_episodes=1, mirror=True)
    assert "mirror-equivariant" in report["hidden"]
    again = train(ENV, "sac", 200, out, eval_every=200, eval_episodes=1, final_episodes=1, resume=tmp_path / "m.checkpoints", mirror=True)
    assert again["steps"] == 600
    a, am, _, hm, swapped = _mirrored_pairs(load_policy(str(out), -np.ones(8), np.ones(8)), np.random.default_rng(4))
    np.testing.assert_allclose(apply(MIRROR_ACTION, a), am, atol=1e-5)
    np.testing.assert_allclose(swapped, hm, atol=1e-5)
