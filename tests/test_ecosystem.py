"""xneuron in the Python ecosystem: the design card's commands verbatim, xarray-readable stores, a library that
leaves the process alone, CLI conventions, and the hand-written copies pinned to what they copy."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def run(*args: str, cwd: Path, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "xneuron_cli", *args], cwd=cwd, capture_output=True, text=True, timeout=600)
    if check and proc.returncode != 0:
        raise AssertionError(f"xneuron {' '.join(args)}: {proc.stdout}\n{proc.stderr}")
    return proc


@pytest.fixture(scope="module")
def card(tmp_path_factory) -> Path:
    """The design card's usage, verbatim, in an empty folder (smaller sizes only where the card names none)."""
    folder = tmp_path_factory.mktemp("card")
    run("rollout", "--env", "metadrive-like", "--episodes", "2", "--steps", "40", cwd=folder)
    run("intervene", "--repeats", "1", cwd=folder)
    run("interpret", cwd=folder)
    run("locate", "--target", "turn_left.yaml", cwd=folder)
    run("edit", "--target", "turn_left.yaml", "--heldout", "1", "--max-iterations", "3", cwd=folder)
    run("dissect", cwd=folder)
    return folder


@pytest.mark.slow
def test_the_design_cards_commands_need_no_other_flags(card):
    assert (card / "xneuron.zarr" / "edit" / "turn_left").is_dir()
    result = json.loads(run("edit", "--target", "turn_left", "--heldout", "1", "--max-iterations", "3", "--json", cwd=card).stdout)
    assert result["target"] == "turn_left" and result["status"] in ("reached", "not_reached")
    bare = run("rollout", "--env", "gym:Pendulum-v1", "--store", "p", cwd=card, check=False)
    assert bare.returncode == 1 and "no bundled policy; pass --policy" in bare.stderr
    missing = run("locate", "--target", "no_such_target", cwd=card, check=False)
    assert missing.returncode == 1 and "name a bundled target" in missing.stderr and "turn_left" in missing.stderr


@pytest.fixture(scope="module")
def library_store(tmp_path_factory) -> Path:
    """Every step of the pipeline in one store, through the library (what the CLI writes, without its start-up)."""
    from xneuron_cli import (DissectConfig, EditConfig, InterveneConfig, LocateConfig, RolloutConfig, Store, dissect, edit,
                             interpret, intervene, load_target, locate, rollout)  # fmt: skip

    folder = tmp_path_factory.mktemp("lib")
    store = Store(folder / "xneuron.zarr")
    rollout(store, RolloutConfig(env="metadrive-like", episodes=2, steps=40), "metadrive-like")
    intervene(store, InterveneConfig(repeats=1))
    interpret(store)
    target = load_target("turn_left")
    locate(store, target, LocateConfig())
    edit(store, target, EditConfig(heldout=1, max_iterations=3))
    dissect(store, DissectConfig())
    return folder


def test_xarray_opens_every_group_with_labelled_coordinates_and_no_warning(library_store):
    card = library_store
    xr = pytest.importorskip("xarray")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tree = xr.open_datatree(card / "xneuron.zarr", engine="zarr")
        interpret = xr.open_zarr(card / "xneuron.zarr", group="interpret")
    assert {"rollout", "intervene", "interpret", "locate", "edit", "dissect"} <= set(tree.children)
    assert tree["rollout"].activations.dims == ("episode", "step", "neuron")
    assert tree["intervene"].delta.dims == ("episode", "moment", "neuron", "attribute")
    impact = interpret.impact.sel(neuron="0:87")
    import zarr

    raw = zarr.open_group(str(card / "xneuron.zarr"), mode="r")
    names = list(raw["rollout"].attrs["neuron_names"])
    assert float(impact) == raw["interpret"]["impact"][names.index("0:87")]
    assert list(interpret.attribute.values) == raw["rollout"].attrs["attribute_names"]
    assert list(interpret.unit.values) == raw["rollout"].attrs["attribute_units"]
    assert int(interpret.layer.sel(neuron="1:5")) == 1
    assert not (card / "xneuron.zarr" / ".locks").exists() and (card / ".xneuron.zarr.locks").is_dir()


def test_importing_and_loading_change_nothing_in_the_process():
    code = """
import os, json, torch
import highway_env  # sets PYGAME_HIDE_SUPPORT_PROMPT itself when imported: not xneuron's doing
torch.set_num_threads(3)
before = dict(os.environ)
import xneuron_cli, numpy as np
from xneuron_cli.config import InterveneConfig, RolloutConfig
from xneuron_cli.policies import load_policy
from xneuron_cli.sim.units import Runtime
p = load_policy("metadrive-like", np.full(2, -1, np.float32), np.ones(2, np.float32))
p.act(np.zeros(24, np.float32))
import gymnasium as gym
env = gym.make("xneuron/MetaDriveLike-v0")
obs, _ = env.reset(seed=0)
changed = {k for k in set(before) | set(os.environ) if before.get(k) != os.environ.get(k)}
print(json.dumps({"changed": sorted(changed), "threads": torch.get_num_threads(), "obs": list(obs.shape), "api": "edit" in xneuron_cli.__all__}))
"""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "SDL_VIDEODRIVER")}
    out = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout)
    assert out == {"changed": [], "threads": 3, "obs": [24], "api": True}


def test_cli_conventions(tmp_path):
    from xneuron_cli import __version__

    assert run("--version", cwd=tmp_path).stdout.strip() == f"xneuron {__version__}"
    assert "Usage:" in run("-h", cwd=tmp_path).stdout and "Usage:" in run("edit", "-h", cwd=tmp_path).stdout
    for args, choice in ((["interpret", "--help"], None), (["intervene", "--normalize", "bogus"], "none"), (["train", "--env", "gym:Ant-v5",
                         "--algo", "foo", "--steps", "1", "--out", "x.zip"], "ppo")):  # fmt: skip
        proc = run(*args, cwd=tmp_path, check=False)
        if choice:
            lines = [line for line in proc.stderr.splitlines() if line.strip()]
            assert proc.returncode == 2 and choice in proc.stderr and len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert "--install-completion" in run("--help", cwd=tmp_path).stdout
    assert (ROOT / "xneuron_cli" / "py.typed").exists()


def test_in_memory_models_get_the_same_hooks(tmp_path):
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO

    from xneuron_cli import InterveneConfig, RolloutConfig, Runtime, Store, interpret, intervene, rollout
    from xneuron_cli.policies import Policy, load_policy

    model = PPO("MlpPolicy", gym.make("Pendulum-v1"), policy_kwargs={"net_arch": [16]}, seed=0)
    model.save(tmp_path / "ppo.zip")
    live = Policy.from_sb3(model)
    saved = load_policy(str(tmp_path / "ppo.zip"), model.action_space.low, model.action_space.high)
    obs = np.random.default_rng(0).normal(size=(8, 3)).astype(np.float32)
    for a, b in zip(live.act(obs), saved.act(obs)):
        np.testing.assert_array_equal(a, b)
    net = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    wrapped = Policy.from_module(net, [-2.0], [2.0])
    store = Store(tmp_path / "mem")
    rollout(store, RolloutConfig(env="gym:Pendulum-v1", episodes=1, steps=12), wrapped)
    intervene(store, InterveneConfig(repeats=1), Runtime(policy=wrapped))
    interpret(store)
    assert store.group("interpret")["impact"].shape == (8,) and wrapped.neuron_names == [f"0:{k}" for k in range(8)]


def test_dissect_stft_and_locate_nnls_equal_scipys():
    signal = pytest.importorskip("scipy.signal")
    optimize = pytest.importorskip("scipy.optimize")
    from xneuron_cli.baselines.dissect import stft
    from xneuron_cli.method.locate import small_nnls

    x = np.random.default_rng(4).normal(size=150)
    ours = stft(x, 32)  # (frames, bins): Hann (numpy's symmetric), hop 16, not centred
    window = np.hanning(32)
    _, _, ref = signal.stft(x, window=window, nperseg=32, noverlap=16, boundary=None, padded=False, detrend=False)
    np.testing.assert_allclose(ours.T / window.sum(), ref, rtol=1e-10, atol=1e-12)
    rng = np.random.default_rng(5)
    for k in (1, 2, 3, 4):
        rows, target = rng.normal(size=(k, 9)), rng.normal(size=9)
        coef, residual = small_nnls(rows, target, signed=False)
        want, want_residual = optimize.nnls(rows.T, target)
        np.testing.assert_allclose(coef, want, atol=1e-9)
        assert residual == pytest.approx(want_residual, abs=1e-9)


def test_driving_traffic_equals_highway_envs_idm_vehicle_on_a_dense_scene():
    """The scalar-math IDM/MOBIL copy (envs/driving/traffic.py ``_Traffic``) against highway-env's own ``IDMVehicle``,
    built with the same state on the same road: acceleration toward the same neighbours, and steering."""
    from highway_env.vehicle.behavior import IDMVehicle

    from xneuron_cli.envs.driving import make_env
    from xneuron_cli.envs.driving.traffic import _Traffic

    env = make_env(density=6)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(40):
        env.step(rng.uniform(-0.2, 0.2, 2).astype(np.float32))
    traffic = [v for v in env.unwrapped.road.vehicles if isinstance(v, _Traffic)]
    assert len(traffic) >= 10
    compared = 0
    for v in traffic:
        twin = IDMVehicle(v.road, v.position.copy(), v.heading, v.speed, target_lane_index=v.target_lane_index,
                          target_speed=v.target_speed)  # fmt: skip
        twin.DELTA, twin.TIME_WANTED, twin.DISTANCE_WANTED = v.DELTA, v.TIME_WANTED, v.DISTANCE_WANTED
        front, rear = v.road.neighbour_vehicles(v, v.lane_index)
        assert IDMVehicle.acceleration(twin, twin, front, rear) == pytest.approx(v.acceleration(v, front, rear), rel=1e-9, abs=1e-9)
        assert IDMVehicle.steering_control(twin, v.target_lane_index) == pytest.approx(v.steering_control(v.target_lane_index), rel=1e-9, abs=1e-12)
        compared += front is not None
    assert compared >= 5
