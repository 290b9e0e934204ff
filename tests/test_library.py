"""The library from a notebook: scoped edits and hooks that leave the user's modules as they were, traces by layer
name, a found edit run in one's own gymnasium loop, targets by name, reprs, and the worked example."""

import gc
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

import xneuron_cli as xn
from xneuron_cli.errors import XNeuronError

ROOT = Path(__file__).resolve().parents[1]


def user_net() -> nn.Sequential:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(5, 16), nn.Tanh(), nn.Linear(16, 8), nn.ReLU(), nn.Linear(8, 2))


def as_user_left_it(net: nn.Module) -> list:
    """Every hook and instance attribute xneuron could leave on the modules."""
    return [(m._forward_hooks.copy(), m._forward_pre_hooks.copy(), "forward" in vars(m)) for m in net.modules()]


OBS = np.random.default_rng(0).normal(size=(3, 5)).astype(np.float32)


def test_a_closed_or_dropped_policy_leaves_the_users_module_as_it_was():
    net = user_net()
    before, plain = as_user_left_it(net), net(torch.as_tensor(OBS)).detach()
    policy = xn.Policy.from_module(net, -np.ones(2), np.ones(2))
    assert net[1]._forward_hooks and "forward" in vars(net[0])  # hooked while it is open
    with policy.edited({"0:3": 2.0}), policy.hooks({1: lambda h: h * 0.5}):
        policy(OBS)
    policy.close()
    assert as_user_left_it(net) == before and policy.closed
    torch.testing.assert_close(net(torch.as_tensor(OBS)), plain, rtol=0, atol=0)
    with pytest.raises(XNeuronError, match="closed"):
        policy(OBS)
    with xn.Policy.from_module(net, -np.ones(2), np.ones(2)) as scoped:  # a with block closes it
        scoped(OBS)
    assert as_user_left_it(net) == before
    dropped = xn.Policy.from_module(net, -np.ones(2), np.ones(2))
    del dropped
    gc.collect()
    assert as_user_left_it(net) == before


def test_an_sb3_model_wrapped_in_memory_is_unhooked_on_close():
    from stable_baselines3 import PPO

    model = PPO("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [8, 8]}, seed=0, device="cpu")
    before = as_user_left_it(model.policy)
    with xn.Policy.from_sb3(model) as policy:
        policy(np.zeros(3, np.float32))
        assert as_user_left_it(model.policy) != before
    assert as_user_left_it(model.policy) == before


def test_edited_is_the_offset_of_act_and_applies_to_the_modules_own_calls():
    net = user_net()
    policy = xn.Policy.from_module(net, -np.ones(2), np.ones(2))
    offset = np.zeros(policy.n_neurons, np.float32)
    offset[3], offset[16 + 2] = 2.0, -1.5  # 0:3 and 1:2
    by_offset = policy.act(OBS, offset=np.tile(offset, (3, 1)))
    with policy.edited({"0:3": 2.0}):
        with policy.edited({"1:2": -1.5}):  # blocks nest and add
            inside = policy.act(OBS)
            raw = net(torch.as_tensor(OBS)).detach().numpy()
        assert policy.editing
    assert not policy.editing
    for got, want in zip(inside, by_offset):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(np.clip(raw, -1, 1), by_offset[0])  # net(x) itself is edited inside the block
    h = np.tanh(OBS @ net[0].weight.detach().numpy().T + net[0].bias.detach().numpy())  # independently, in numpy
    h[:, 3] += 2.0
    np.testing.assert_allclose(policy.trace(OBS)["0"][:, 3] + 2.0, h[:, 3], rtol=1e-5)
    with pytest.raises(RuntimeError), policy.edited({"0:3": 9.0}):  # an exception inside still closes the block
        raise RuntimeError
    assert not policy.editing
    with pytest.raises(XNeuronError, match="does not exist"):
        policy.edited({"2:0": 1.0}).__enter__()


def test_trace_is_keyed_by_layer_name_and_user_hooks_are_removed_on_exit():
    policy = xn.Policy.from_module(user_net(), -np.ones(2), np.ones(2))
    actions, flat = policy.act(OBS)
    trace = policy.trace(OBS)
    assert list(trace) == ["0", "1"] and trace["0"].shape == (3, 16) and trace["1"].shape == (3, 8)
    np.testing.assert_array_equal(np.concatenate([trace["0"], trace["1"]], axis=1), flat)
    seen = []
    with policy.hooks({"1": lambda h: seen.append(h.shape) or torch.zeros_like(h)}):
        zeroed = policy.trace(OBS)["1"]
    assert seen == [(3, 8)] and not zeroed.any()
    np.testing.assert_array_equal(policy.trace(OBS)["1"], trace["1"])  # gone after the block
    with pytest.raises(XNeuronError, match="layer '7' does not exist"):
        policy.hooks({"7": abs}).__enter__()


def test_steps_refuse_a_policy_with_an_edit_on(tmp_path):
    env = gym.make("Pendulum-v1")
    net = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 1))
    policy = xn.Policy.from_module(net, env.action_space.low, env.action_space.high)
    with policy.edited({"0:1": 1.0}), pytest.raises(XNeuronError, match="inside an edited"):
        xn.rollout(xn.Store(tmp_path / "s"), xn.RolloutConfig(env="gym:Pendulum-v1", episodes=1, steps=5), policy)


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """The README's metadrive-like pipeline, through the library: ``edit`` right after ``rollout`` runs the steps
    between with their defaults, and takes the target by name."""
    store = xn.Store(tmp_path_factory.mktemp("lib") / "drive")
    xn.rollout(store, xn.RolloutConfig(env="metadrive-like", episodes=4, steps=120, seed=0), "metadrive-like")
    result = xn.edit(store, "turn_left")
    return store, result, result.ran


@pytest.mark.slow  # a second pipeline, by hand: make test stays under 5 minutes
def test_edit_right_after_rollout_runs_the_steps_between_as_the_readme_does(drive, tmp_path):
    store, result, _ = drive
    assert store.notes == ["ran intervene first, with its defaults (the store had none)",
                           "ran interpret first, with its defaults (the store had none)",
                           "located turn_left first, with locate's defaults (top 3)"]  # fmt: skip
    by_hand = xn.Store(tmp_path / "by-hand")  # the README's commands, one step at a time
    xn.rollout(by_hand, xn.RolloutConfig(env="metadrive-like", episodes=4, steps=120, seed=0), "metadrive-like")
    xn.intervene(by_hand, xn.InterveneConfig(window=1, repeats=4))
    xn.interpret(by_hand)
    xn.locate(by_hand, "turn_left", xn.LocateConfig(top=5))
    again = xn.edit(by_hand, "turn_left")
    np.testing.assert_array_equal(by_hand.read("intervene", "delta"), store.read("intervene", "delta"))
    assert again.to_json() == result.to_json()


def test_edit_takes_a_target_by_name_and_locates_it_first(drive):
    store, result, status = drive
    assert status == "new" and result.target == "turn_left" and result.status == "reached" and not result.cached
    located = xn.locate(store, "turn_left")
    assert located.cached and result.neuron == located.neurons[0] == located["candidates"][0]["neuron"]  # the top one
    assert repr(located).startswith(f"Ranking('turn_left', {located.n_candidates} candidates, best ['{result.neuron}'")
    assert xn.edit(store, "turn_left").cached and xn.EditResult.read(store, "turn_left").ran is None  # read back: no run
    assert repr(result) == (f"EditResult('turn_left', reached, neuron {result.neuron} + {result.value:.3g}, "
                            f"share {result.share:.2f}, held out {result.heldout_share:.2f})")  # fmt: skip
    assert repr(xn.RolloutInfo.read(store)) == "RolloutInfo('metadrive-like', policy='metadrive-like', 4x120 steps, 256 neurons [128, 128], 6 attributes)"
    assert repr(store) == f"Store({str(store.path)!r}, steps=[rollout, intervene, interpret, locate/turn_left, edit/turn_left])"


def test_a_found_edit_in_ones_own_gymnasium_loop_is_the_stored_edited_run(drive):
    """apply() switches the edit on for the steps it was found for: the loop's attributes are, bit for bit, the ones
    edit stored for the same episode (its context_* arrays), edited and not."""
    store, result, _ = drive
    group = store.group("edit/turn_left")
    stored = {False: group["context_baseline"][:], True: group["context_edited"][:]}
    seed = int(store.read("rollout", "episode_seeds")[1])
    env = gym.make("xneuron/MetaDriveLike-v0")
    policy = xn.load_policy("metadrive-like", env.action_space.low, env.action_space.high)
    first = result.start - result.context["before"]
    for edited in (False, True):
        loop = xn.apply(result, env, policy) if edited else env
        obs, info = loop.reset(seed=seed)
        attributes, switched = [], []
        for _ in range(first + stored[edited].shape[1]):
            switched.append(info.get("xneuron_edit"))
            obs, _, terminated, truncated, info = loop.step(policy(obs))
            attributes.append(env.unwrapped.attributes().copy())
            assert not (terminated or truncated)
        np.testing.assert_array_equal(np.array(attributes)[first:], stored[edited][1])
        if edited:
            on = [t for t, s in enumerate(switched) if s]
            assert on == list(range(result.start, result.start + result.duration)) and not policy.editing
            loop.close()
    assert not policy.editing and repr(policy).startswith("Policy('metadrive-like'")


@pytest.mark.slow  # its own rollout and edit in a subprocess; CI runs it with the slow tests
def test_the_notebook_example_runs(tmp_path):
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy", "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, str(ROOT / "examples/notebook.py")], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=600)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    assert "reached the target with neuron" in done.stdout and (tmp_path / "runs/notebook.png").stat().st_size > 10_000
    assert "edit/turn_left]" in done.stdout.splitlines()[0]


def test_commanded_env_takes_a_policy_object():
    from xneuron_cli.commands.files import CommandsFile
    from xneuron_cli.commands.gym_env import CommandedEnv

    commands = CommandsFile(commands={"turn_left": {"key": "left", "edits": [{"neuron": "0:87", "value": 7.634}]}})
    env = gym.make("xneuron/MetaDriveLike-v0")
    policy = xn.load_policy("metadrive-like", env.action_space.low, env.action_space.high)
    by_object, by_name = CommandedEnv("metadrive-like", policy, commands), CommandedEnv("metadrive-like", "metadrive-like", commands)
    runs = []
    for commanded in (by_object, by_name):
        obs, _ = commanded.reset(seed=3)
        runs.append([commanded.step(int(t >= 5))[0] for t in range(10)])
        commanded.close()
    np.testing.assert_array_equal(runs[0], runs[1])
    assert by_object.policy is policy


def test_a_steps_arrays_come_back_labelled_and_steps_say_how_they_ran(drive):
    store, result, _ = drive
    interpretation = store.dataset("interpret")
    impact = interpretation.impact.sel(neuron=result.neuron).values
    assert impact == store.read("interpret", "impact")[result.index]
    names = xn.Store(store.path).group("rollout").attrs["attribute_names"]
    assert list(interpretation.attribute.values) == names
    again = xn.interpret(store)
    assert again.ran == "cached" and again.cached and again.config == store.group("interpret").attrs["config"]
    with pytest.raises(XNeuronError, match="has no dissect yet"):
        store.dataset("dissect")
