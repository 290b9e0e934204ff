"""Every policy format loads into the same hooked Policy and acts exactly as its own library would."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from xneuron_cli.errors import XNeuronError
from xneuron_cli.policies import load_policy


def numpy_actor(path, obs):
    """The forward pass exactly as ../shared/external-policies/README.md states it, in float64 numpy."""
    p = {k: v.astype(np.float64) for k, v in np.load(path).items()}
    h1 = np.tanh(obs @ p["action_1.kernel"] + p["action_1.bias"])
    h2 = np.tanh(h1 @ p["action_2.kernel"] + p["action_2.bias"])
    out = h2 @ p["action_out.kernel"] + p["action_out.bias"]
    return np.tanh(out[:, : out.shape[1] // 2]), np.concatenate([h1, h2], axis=1)


def test_rllib_npz_matches_the_documented_forward_pass(walker_npz):
    policy = load_policy(str(walker_npz), -np.ones(6), np.ones(6))
    assert policy.layer_sizes == [256, 256] and policy.n_neurons == 512 and policy.obs_size == 17
    obs = np.random.default_rng(0).normal(size=(5, 17))
    actions, acts = policy.act(obs)
    want_actions, want_acts = numpy_actor(walker_npz, obs)
    np.testing.assert_allclose(actions, want_actions, atol=2e-5)
    np.testing.assert_allclose(acts, want_acts, atol=2e-5)


def test_offset_is_added_to_the_activation_not_written_over_it(walker_npz):
    policy = load_policy(str(walker_npz), -np.ones(6), np.ones(6))
    obs = np.random.default_rng(1).normal(size=17)
    _, plain = policy.act(obs)
    offset = np.zeros(512)
    offset[300] = 2.5
    _, edited = policy.act(obs, offset)
    assert edited[300] == pytest.approx(plain[300] + 2.5, abs=1e-6)
    np.testing.assert_array_equal(edited[:256], plain[:256])  # layer 0 is upstream of the edit
    np.testing.assert_array_equal(np.delete(edited[256:], 300 - 256), np.delete(plain[256:], 300 - 256))


def test_a_first_layer_offset_changes_the_second_layer_and_the_action(walker_npz):
    policy = load_policy(str(walker_npz), -np.ones(6), np.ones(6))
    obs = np.random.default_rng(2).normal(size=17)
    a0, h0 = policy.act(obs)
    offset = np.zeros(512)
    offset[7] = 5.0
    a1, h1 = policy.act(obs, offset)
    assert not np.allclose(h0[256:], h1[256:]) and not np.allclose(a0, a1)
    # after the call the hook is off again
    a2, h2 = policy.act(obs)
    np.testing.assert_array_equal(a2, a0)


@pytest.mark.parametrize("algo", ["PPO", "A2C", "SAC", "TD3"])
def test_sb3_zip_acts_like_sb3_predict(tmp_path, algo):
    import stable_baselines3 as sb3

    env = gym.make("Pendulum-v1")
    model = getattr(sb3, algo)("MlpPolicy", env, seed=0, policy_kwargs={"net_arch": [16, 8]}, device="cpu")
    path = tmp_path / f"{algo}.zip"
    model.save(path)
    policy = load_policy(str(path), env.action_space.low, env.action_space.high)
    assert policy.layer_sizes == [16, 8]
    obs = np.random.default_rng(3).uniform(-1, 1, size=(6, 3)).astype(np.float32)
    want, _ = model.predict(obs, deterministic=True)
    got, acts = policy.act(obs)
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert acts.shape == (6, 24)


def test_torchscript_mlp_is_rebuilt_with_the_same_outputs(tmp_path):
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.ReLU(), torch.nn.Linear(8, 4), torch.nn.Tanh(), torch.nn.Linear(4, 1))
    path = tmp_path / "p.pt"
    torch.jit.script(net).save(str(path))
    policy = load_policy(str(path), np.array([-2.0]), np.array([2.0]), trust=True)  # TorchScript is a program: trusted here
    assert policy.layer_sizes == [8, 4] and policy.kind == "torchscript"
    obs = np.random.default_rng(4).normal(size=(5, 3)).astype(np.float32)
    with torch.no_grad():
        want = np.clip(net(torch.as_tensor(obs)).numpy(), -2, 2)
    np.testing.assert_allclose(policy.act(obs)[0], want, atol=1e-6)


def test_torchscript_that_is_not_a_plain_mlp_is_refused(tmp_path):
    class Skip(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.a, self.b = torch.nn.Linear(3, 3), torch.nn.Tanh()

        def forward(self, x):
            return x + self.b(self.a(x))

    path = tmp_path / "skip.pt"
    torch.jit.script(Skip()).save(str(path))
    with pytest.raises(XNeuronError, match="not a plain MLP"):
        load_policy(str(path), -np.ones(3), np.ones(3), trust=True)


@pytest.mark.parametrize(
    "content, suffix, message",
    [(b"not a policy", ".npz", "not a readable .npz"), (b"junk", ".bin", "unknown policy format"), (b"junk", ".pt", "not a TorchScript")],
)
def test_unreadable_files_get_one_line_errors(tmp_path, content, suffix, message):
    path = tmp_path / f"p{suffix}"
    path.write_bytes(content)
    with pytest.raises(XNeuronError, match=message):
        load_policy(str(path), -np.ones(2), np.ones(2), trust=True)


def test_unknown_policy_name():
    with pytest.raises(XNeuronError, match="neither a bundled policy"):
        load_policy("no-such-policy", -np.ones(2), np.ones(2))


def test_overwrite_replaces_the_activation_and_nan_keeps_it(walker_npz):
    policy = load_policy(str(walker_npz), -np.ones(6), np.ones(6))
    obs = np.random.default_rng(5).normal(size=17)
    a0, plain = policy.act(obs)
    written = np.full(512, np.nan)
    written[20] = 0.75
    a1, edited = policy.act(obs, overwrite=written)
    assert edited[20] == pytest.approx(0.75) and plain[20] != pytest.approx(0.75)
    np.testing.assert_array_equal(np.delete(edited[:256], 20), np.delete(plain[:256], 20))
    assert not np.allclose(edited[256:], plain[256:]) and not np.allclose(a0, a1)
    a2, _ = policy.act(obs, overwrite=np.full(512, np.nan))
    np.testing.assert_array_equal(a2, a0)


@pytest.mark.parametrize("spec", ["metadrive-like", "halfcheetah-forward", "walker"])
def test_by_row_batch_gives_every_row_its_batch1_result_bit_for_bit(spec, walker_npz):
    """Lockstep branching rests on this; a plain batched forward differs in the last bits (checked too)."""
    low, high = (-np.ones(2), np.ones(2)) if spec == "metadrive-like" else (-np.ones(6), np.ones(6))
    policy = load_policy(str(walker_npz) if spec == "walker" else spec, low, high)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(96, policy.obs_size)).astype(np.float32)
    offset = np.zeros((96, policy.n_neurons), np.float32)
    offset[np.arange(96), np.arange(96)] = 3.0
    rows = [policy.act(o, off) for o, off in zip(obs, offset)]
    actions, activations = policy.act(obs, offset, by_row=True)
    np.testing.assert_array_equal(actions, np.stack([a for a, _ in rows]))
    np.testing.assert_array_equal(activations, np.stack([h for _, h in rows]))
    plain, _ = policy.act(obs, offset)
    assert np.abs(plain - actions).max() < 1e-4  # the same forward, up to rounding
