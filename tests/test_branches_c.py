"""Lockstep MuJoCo branches stepped in C (``envs/mujoco/batch.py``), and branching from recorded states.

Both must give the bits the Python paths give: the C step against the thread path (and so against one branch
at a time), a recorded state against replaying the episode up to it.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from helpers import ANT_KWARGS, cli, falling_episode

from xneuron_cli.config import InterveneConfig, RolloutConfig
from xneuron_cli.envs.mujoco import batch as mujoco_batch
from xneuron_cli.method.intervene import intervene, intervene_moment
from xneuron_cli.sim.branching import Edit, branch, branches
from xneuron_cli.method.rollout import rollout, run_episode
from xneuron_cli.sim.pair import open_pair
from xneuron_cli.sim.snapshots import moment_snapshot, recorded_snapshot, replay
from xneuron_cli.store import Store
from xneuron_cli.sim.units import Runtime

WALKER = "gym:Walker2d-v5"
FALLING_WALKER = str(Path(__file__).parent / "data" / "walker2d-70k-falls.zip")


def require_c() -> None:
    """The C path needs a C compiler; CI (``XNEURON_REQUIRE_C=1``) fails instead of skipping without one."""
    loaded = mujoco_batch.libraries()
    if isinstance(loaded, str):
        if os.environ.get("XNEURON_REQUIRE_C") == "1":
            pytest.fail(f"the C branch step is not available: {loaded}")
        pytest.skip(f"the C branch step is not available here: {loaded}")


def thread_path(monkeypatch) -> None:
    monkeypatch.setenv("XNEURON_BRANCHES", "python")


def falling_walker_moment():
    """Branches from 4 steps before this walker falls, so that some branches end inside the window.

    The fall's step is found here, not written down: on one CPU it was step 205, on another 210 (rounding)."""
    env, pol = open_pair(WALKER, {}, FALLING_WALKER)
    rec = falling_episode(env, pol)
    start = int(rec["length"]) - 5
    snap = (rec["states"][start], rec["observations"][start])
    offsets = np.zeros((40, pol.n_neurons), np.float32)
    offsets[np.arange(1, 40), np.arange(1, 40) * 13] = np.linspace(-25, 25, 39)
    return env, pol, snap, offsets


def test_the_c_step_builds_from_source_and_reads_what_the_observation_reads(tmp_path, monkeypatch, ant_npz):
    monkeypatch.setenv("XNEURON_CACHE", str(tmp_path))
    built = mujoco_batch.build()
    assert built.parent == tmp_path and built.stat().st_size > 0
    assert mujoco_batch.build() == built  # cached: the same source and MuJoCo are not compiled twice
    require_c()
    env, _ = open_pair("gym:Ant-v4", ANT_KWARGS, str(ant_npz))
    env.reset(0)
    env.restore_many([env.snapshot()] * 3)
    env.step_many(np.arange(3), np.zeros((3, 8), np.float32))
    assert env._fields == ["cfrc_ext", "qpos", "qvel"]  # Ant-v4's contact forces come from mj_rnePostConstraint


def test_c_step_equals_thread_path_bit_for_bit_on_ant_with_contact_forces(monkeypatch, ant_npz):
    require_c()
    env, pol = open_pair("gym:Ant-v4", ANT_KWARGS, str(ant_npz))
    rec = run_episode(env, pol, 11, 40)
    snap = (rec["states"][25], rec["observations"][25])
    magnitude = 10 * float(np.nanmean(np.abs(rec["activations"])))
    offsets = np.zeros((pol.n_neurons, pol.n_neurons), np.float32)
    np.fill_diagonal(offsets, magnitude)
    fast = branches(env, pol, snap, Edit(offsets), 4).attributes
    assert env._fields  # the C path ran
    thread_path(monkeypatch)
    other, pol_other = open_pair("gym:Ant-v4", ANT_KWARGS, str(ant_npz))
    slow = branches(other, pol_other, snap, Edit(offsets), 4).attributes
    assert other._fields == []
    assert np.abs(fast - fast[:1]).max() > 0  # the interventions changed something
    np.testing.assert_array_equal(fast, slow)


def test_c_step_branches_that_end_hold_and_do_not_depend_on_lanes_or_threads(monkeypatch):
    require_c()
    env, pol, snap, offsets = falling_walker_moment()
    got = branches(env, pol, snap, Edit(offsets), 8).attributes
    ended = 0
    for row in range(len(offsets)):
        want, _, was_ended = branch(env, pol, snap, Edit(offsets[row]), 8)
        np.testing.assert_array_equal(got[row], want)
        ended += was_ended
    assert ended >= 1
    for threads in ("1", "3"):  # 1 thread: one lane; 3: two lanes on three threads
        monkeypatch.setenv("XNEURON_THREADS", threads)
        other, pol_other = open_pair(WALKER, {}, FALLING_WALKER)
        assert other.lanes == (1 if threads == "1" else 2)
        np.testing.assert_array_equal(branches(other, pol_other, snap, Edit(offsets), 8).attributes, got)


def test_without_a_compiler_lockstep_says_so_and_gives_the_same_bits(tmp_path, monkeypatch):
    require_c()
    env, pol, snap, offsets = falling_walker_moment()
    want = branches(env, pol, snap, Edit(offsets), 6).attributes
    monkeypatch.setenv("XNEURON_CACHE", str(tmp_path / "empty"))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    mujoco_batch._load.cache_clear()
    mujoco_batch._NOTED.clear()
    try:
        assert "cannot run" in mujoco_batch.libraries()
        other, pol_other = open_pair(WALKER, {}, FALLING_WALKER)
        with pytest.warns(RuntimeWarning, match="slower thread path"):
            got = branches(other, pol_other, snap, Edit(offsets), 6).attributes
    finally:
        mujoco_batch._load.cache_clear()
    assert other._fields == []
    np.testing.assert_array_equal(got, want)


def test_recorded_states_are_the_replayed_snapshots_bit_for_bit():
    env, pol = open_pair(WALKER, {}, FALLING_WALKER)
    rec = run_episode(env, pol, 77, 60)
    assert rec["states"].shape == (60, env.state_size) and not np.isnan(rec["states"]).any()
    rollout_like = {"episode_seeds": [77], **{k: rec[k][None] for k in ("actions", "observations", "attributes", "states")}}
    replayed = replay(env, 77, rec["actions"], rec["observations"], 59, {0, 13, 59})
    for t, (state, obs) in replayed.items():
        recorded = recorded_snapshot(rollout_like, 0, t)
        np.testing.assert_array_equal(recorded[0], state)
        np.testing.assert_array_equal(recorded[1], obs)
        np.testing.assert_array_equal(moment_snapshot(env, rollout_like, 0, t)[0], state)
    # one moment's deltas: from the recorded state and by replaying (a rollout without states)
    without = {k: v for k, v in rollout_like.items() if k != "states"}
    np.testing.assert_array_equal(
        intervene_moment(env, pol, rollout_like, 0, 30, 3.0, 2), intervene_moment(env, pol, without, 0, 30, 3.0, 2)
    )


def test_a_store_without_recorded_states_intervenes_to_the_same_arrays(tmp_path):
    """Stores written before rollout recorded states are replayed instead, to the same deltas."""
    stores = []
    for name in ("with", "without"):
        store = Store(tmp_path / name)
        rollout(store, RolloutConfig(env=WALKER, episodes=2, steps=50, seed=4), FALLING_WALKER)
        if name == "without":
            del store.root["rollout"]["states"]
        intervene(store, InterveneConfig(window=2, repeats=2, seed=1))
        stores.append(store)
    with_states, without = (s.group("intervene") for s in stores)
    assert np.abs(with_states["delta"][:]).max() > 0
    np.testing.assert_array_equal(with_states["delta"][:], without["delta"][:])
    np.testing.assert_array_equal(with_states["t0"][:], without["t0"][:])


def test_a_forced_rerun_in_the_same_process_uses_its_new_settings(tmp_path):
    """intervene's units keep the store's arrays open per process; a rerun with another magnitude must not
    reuse them."""
    store = Store(tmp_path / "run")
    rollout(store, RolloutConfig(env=WALKER, episodes=1, steps=40, seed=2), FALLING_WALKER)
    intervene(store, InterveneConfig(magnitude=1.0, window=1, repeats=2, seed=0))
    small = store.group("intervene")["delta"][:]
    intervene(store, InterveneConfig(magnitude=8.0, window=1, repeats=2, seed=0), Runtime(force=True))
    large = store.group("intervene")["delta"][:]
    assert store.group("intervene").attrs["magnitude"] == 8.0
    fresh = Store(tmp_path / "fresh")
    rollout(fresh, RolloutConfig(env=WALKER, episodes=1, steps=40, seed=2), FALLING_WALKER)
    intervene(fresh, InterveneConfig(magnitude=8.0, window=1, repeats=2, seed=0))
    np.testing.assert_array_equal(large, fresh.group("intervene")["delta"][:])
    assert not np.array_equal(small, large)


def test_the_cli_says_in_one_line_when_the_c_step_cannot_be_built(tmp_path, monkeypatch):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setenv("XNEURON_CACHE", str(tmp_path / "cache"))
    store = tmp_path / "run"
    cli("rollout", "--env", WALKER, "--policy", FALLING_WALKER, "--episodes", "1", "--steps", "30", "--store", store, check=True)
    proc = cli("intervene", "--store", store, "--window", "1", "--repeats", "1", check=True)
    notes = [line for line in proc.stderr.splitlines() if line.startswith("note:")]
    assert len(notes) == 1 and "install a C compiler or set CC" in notes[0], proc.stderr
    assert "Traceback" not in proc.stderr and "RuntimeWarning" not in proc.stderr


def test_the_c_step_runs_on_the_envs_live_model():
    """An env that edits its model after the C step was set up (domain randomisation) is stepped with the edit."""
    require_c()
    env, pol, snap, offsets = falling_walker_moment()
    before = branches(env, pol, snap, Edit(offsets), 4).attributes
    env.model.body_mass[1] *= 1.5
    heavier = branches(env, pol, snap, Edit(offsets), 4).attributes
    assert not np.array_equal(before, heavier)
    for row in (0, 5, 39):
        np.testing.assert_array_equal(heavier[row], branch(env, pol, snap, Edit(offsets[row]), 4).attributes)
