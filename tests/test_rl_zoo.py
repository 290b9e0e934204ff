"""Policies as RL researchers have them: SB3 models trained under VecNormalize and saved rl-zoo3's way, sb3-contrib's
TQC, and stores that move between Python (``Policy.from_sb3``) and the command line. Each model is trained here."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import cli, messages

from xneuron_cli.config import InterveneConfig, RolloutConfig
from xneuron_cli.errors import XNeuronError
from xneuron_cli.method.interpret import interpret
from xneuron_cli.method.intervene import intervene
from xneuron_cli.method.rollout import rollout
from xneuron_cli.policies import Policy, load_policy
from xneuron_cli.policies.normalize import read_vecnormalize
from xneuron_cli.sim.units import Runtime
from xneuron_cli.store import Store

HOPPER = "Hopper-v5"


@pytest.fixture(scope="module")
def zoo(tmp_path_factory):
    """A PPO trained a few hundred steps on Hopper under VecNormalize, saved as rl-zoo3 saves its agents:
    ``<folder>/Hopper-v5.zip`` and ``<folder>/Hopper-v5/vecnormalize.pkl``."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    folder = tmp_path_factory.mktemp("zoo") / "ppo" / "Hopper-v5_1"
    venv = VecNormalize(DummyVecEnv([lambda: gym.make(HOPPER)]))
    model = PPO("MlpPolicy", venv, n_steps=256, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(512)
    (folder / HOPPER).mkdir(parents=True)
    model.save(folder / f"{HOPPER}.zip")
    venv.save(str(folder / HOPPER / "vecnormalize.pkl"))
    return folder, model, venv


def observations(n: int = 40) -> np.ndarray:
    env, out = gym.make(HOPPER), []
    obs, _ = env.reset(seed=3)
    for _ in range(n):
        out.append(obs)
        obs, *_ = env.step(env.action_space.sample())
    return np.asarray(out, np.float32)  # what xneuron's env adapter hands the policy


def test_vecnormalize_statistics_are_applied_as_sb3_applies_them_bit_for_bit(zoo):
    folder, model, venv = zoo
    assert np.max(venv.obs_rms.var) / np.min(venv.obs_rms.var) > 10  # raw observations would be far off
    space = gym.make(HOPPER).action_space
    obs = observations()
    torch.set_num_threads(1)  # xneuron's forwards run on one thread: compare the same kernels
    want = model.predict(venv.normalize_obs(obs), deterministic=True)[0]
    for spec, stats in ((folder, None), (folder / f"{HOPPER}.zip", None), (folder / f"{HOPPER}.zip", folder / HOPPER / "vecnormalize.pkl")):
        policy = load_policy(str(spec), space.low, space.high, normalizer=stats)
        assert policy.normalizer is not None and policy.normalizer.source == str((folder / HOPPER / "vecnormalize.pkl").resolve())
        np.testing.assert_array_equal(policy.act(obs)[0], want)
    raw = load_policy(str(folder / f"{HOPPER}.zip"), space.low, space.high)
    raw.normalized(None)
    assert np.abs(raw.act(obs)[0] - want).max() > 1e-3  # without the statistics it acts otherwise


def test_one_fingerprint_for_the_file_and_the_model_in_memory(zoo, tmp_path):
    """A store made from the model in Python is continued on the command line with the saved zip."""
    folder, model, _ = zoo
    in_memory = Policy.from_sb3(model)
    space = gym.make(HOPPER).action_space
    assert in_memory.fingerprint == load_policy(str(folder / f"{HOPPER}.zip"), space.low, space.high).fingerprint
    store = Store(tmp_path / "py")
    rollout(store, RolloutConfig(env=f"gym:{HOPPER}", episodes=1, steps=30, seed=0), in_memory)
    intervene(store, InterveneConfig(window=1, repeats=1), Runtime(policy=in_memory))
    interpret(store)
    (tmp_path / "speed_up.yaml").write_text("name: speed_up\ndelta: {vel_x: 0.5}\n")
    without = cli("edit", "--store", store.path, "--target", tmp_path / "speed_up.yaml", "--max-iterations", "2", "--heldout", "1")
    assert without.returncode == 1 and "--policy FILE" in messages(without.stderr)[0] and "policy=..." not in without.stderr
    done = cli("edit", "--store", store.path, "--target", tmp_path / "speed_up.yaml", "--max-iterations", "2", "--heldout", "1",
               "--policy", folder / f"{HOPPER}.zip", "--json", check=True)  # fmt: skip
    assert json.loads(done.stdout)["status"] in ("reached", "not_reached")
    other = load_policy(str(folder / f"{HOPPER}.zip"), space.low, space.high)
    other.normalized(None)
    assert other.fingerprint != in_memory.fingerprint  # the statistics are part of it


@pytest.mark.slow
def test_an_rl_zoo_folder_goes_through_rollout_and_edit_on_the_command_line(zoo, tmp_path):
    folder, _, venv = zoo
    store = tmp_path / "cli"
    made = cli("rollout", "--env", f"gym:{HOPPER}", "--policy", folder, "--episodes", "2", "--steps", "40", "--store", store, check=True)
    assert "observations normalised as in training, by" in made.stdout
    info = Store(store).group("rollout").attrs["policy_info"]
    assert info["normalizer"]["file"].endswith("Hopper-v5/vecnormalize.pkl") and info["normalizer"]["size"] == 11
    roll = Store(store).group("rollout")
    obs = roll["observations"][0, :10]
    space = gym.make(HOPPER).action_space
    policy = load_policy(str(folder), space.low, space.high)
    recorded = np.stack([policy.act(o)[0] for o in obs])  # one observation at a time, as the rollout ran
    np.testing.assert_array_equal(roll["actions"][0, :10], recorded)  # the recorded actions are the normalised policy's
    np.testing.assert_array_equal(policy.normalizer(obs), venv.normalize_obs(obs))
    cli("intervene", "--store", store, "--repeats", "1", check=True)
    cli("interpret", "--store", store, check=True)
    (tmp_path / "speed_up.yaml").write_text("name: speed_up\ndelta: {vel_x: 0.5}\n")
    result = json.loads(cli("edit", "--store", store, "--target", tmp_path / "speed_up.yaml", "--max-iterations", "2", "--heldout", "1",
                            "--json", check=True).stdout)  # fmt: skip
    assert result["status"] in ("reached", "not_reached") and abs(result["value"]) <= result["bound"]
    listed = cli("policies", folder, check=True).stdout
    assert "PPO (ActorCriticPolicy)" in listed and "activation Tanh" in listed and "observations normalised by" in listed


def test_a_tqc_model_opens_through_the_safe_loader_like_sac(tmp_path):
    from sb3_contrib import TQC

    model = TQC("MlpPolicy", "Pendulum-v1", learning_starts=50, policy_kwargs={"net_arch": [32, 32], "n_quantiles": 5}, seed=0, device="cpu")
    model.learn(120)
    model.save(tmp_path / "tqc.zip")
    policy = load_policy(str(tmp_path / "tqc.zip"), np.array([-2.0], np.float32), np.array([2.0], np.float32), trust=False)
    obs = np.random.default_rng(0).normal(size=(16, 3)).astype(np.float32)
    torch.set_num_threads(1)
    np.testing.assert_array_equal(policy.act(obs)[0], model.predict(obs, deterministic=True)[0])
    assert policy.kind == "sb3:TQCPolicy" and policy.layer_sizes == [32, 32]
    assert policy.fingerprint == Policy.from_sb3(model).fingerprint
    described = json.loads(cli("policies", tmp_path / "tqc.zip", "--json", check=True).stdout)[0]
    assert (described["algorithm"], described["net_arch"], described["activation"]) == ("TQC", [32, 32], "ReLU")


class _Trap:
    def __reduce__(self):
        import os

        return (os.system, ("touch TRAPPED",))


def test_a_statistics_file_that_would_run_code_is_refused_without_running_it(zoo, tmp_path, monkeypatch):
    folder, _, _ = zoo
    monkeypatch.chdir(tmp_path)
    bad = tmp_path / "vecnormalize.pkl"
    bad.write_bytes(pickle.dumps({"obs_rms": _Trap()}))
    with pytest.raises(XNeuronError, match=r"allow it with a trusting\(\) block") as caught:
        read_vecnormalize(bad)
    assert "os.system" in str(caught.value) or "posix.system" in str(caught.value)
    assert not (tmp_path / "TRAPPED").exists()
    proc = cli("rollout", "--env", f"gym:{HOPPER}", "--policy", folder / f"{HOPPER}.zip", "--vecnormalize", bad, "--episodes", "1",
               "--steps", "5", "--store", tmp_path / "s")  # fmt: skip
    assert proc.returncode == 1 and "--trust-policy-code" in messages(proc.stderr)[0] and len(messages(proc.stderr)) == 1
    assert not (tmp_path / "TRAPPED").exists() and not Path(tmp_path / "s" / "rollout").exists()
    (tmp_path / "junk.pkl").write_bytes(b"not a pickle")
    with pytest.raises(XNeuronError, match="not a VecNormalize statistics file"):
        read_vecnormalize(tmp_path / "junk.pkl")
