"""The pipeline on real MuJoCo envs with the external Policy Dissection policies (small sizes)."""

from __future__ import annotations

import json
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest
import zarr

from helpers import ANT_KWARGS, FALL_WITHIN, cli, wait_until_done
from xneuron_cli.method.edit import edit
from xneuron_cli.envs import make_gym
from xneuron_cli.envs.mujoco.env import termination_rule
from xneuron_cli.errors import XNeuronError
from xneuron_cli.method.interpret import interpret
from xneuron_cli.method.intervene import intervene, intervene_moment
from xneuron_cli.sim.branching import Edit, branch, branches
from xneuron_cli.method.locate import locate
from xneuron_cli.config import EditConfig, InterveneConfig, LocateConfig, RolloutConfig, Target
from xneuron_cli.method.rollout import episode_seed, rollout, run_episode
from xneuron_cli.sim.pair import open_from_store, open_pair
from xneuron_cli.sim.snapshots import replay
from xneuron_cli.store import Store
from xneuron_cli.sim.units import Runtime

WALKER = "gym:Walker2d-v5"
#: A walker that falls (the first bundled walker2d-forward, 70,537 SAC steps): the tests of branches that end need one.
FALLING_WALKER = str(Path(__file__).parent / "data" / "walker2d-70k-falls.zip")


@pytest.fixture(scope="module")
def walker_store(tmp_path_factory, walker_npz):
    store = Store(tmp_path_factory.mktemp("walker") / "run")
    rollout(store, RolloutConfig(env=WALKER, episodes=2, steps=40, seed=3), str(walker_npz))
    intervene(store, InterveneConfig(window=2, repeats=2, seed=5))
    return store


def naive_window_sum(store: Store, s: int, t0: int, neuron: int, magnitude: float, window: int) -> np.ndarray:
    """The paper's protocol, independently: rerun episode s from reset with the intervention at t0, no snapshots."""
    env, policy = open_from_store(store)
    roll = store.group("rollout")
    obs = env.reset(int(roll["episode_seeds"][s]))
    offset = np.zeros(policy.n_neurons)
    offset[neuron] = magnitude
    total = np.zeros(len(env.attribute_names))
    for t in range(t0 + window + 1):
        action, _ = policy.act(obs, offset if t == t0 else None)
        obs, _, _, _ = env.step(action)
        if t >= t0:
            total += env.attributes() - roll["attributes"][s, t]
    env.close()
    return total


def test_rollout_records_what_the_issue_names(walker_store):
    g = walker_store.group("rollout")
    assert g["activations"].shape == (2, 40, 512) and g["attributes"].shape == (2, 40, 20)
    assert g["observations"].shape == (2, 40, 17) and g["actions"].shape == (2, 40, 6)
    assert g.attrs["neuron_names"][:2] == ["0:0", "0:1"] and g.attrs["neuron_names"][-1] == "1:255"
    assert g.attrs["attribute_names"][:3] == ["vel_x", "vel_y", "vel_z"]
    # the robot walks forward along its own x axis, and activations are tanh outputs
    assert np.nanmean(g["attributes"][:, 10:, 0]) > 0.5
    assert np.nanmax(np.abs(g["activations"][:])) <= 1.0


def test_branched_delta_equals_an_independent_naive_rerun(walker_store):
    g = walker_store.group("intervene")
    magnitude, t0 = g.attrs["magnitude"], g["t0"][:]
    for s, r, n in [(0, 0, 3), (1, 1, 300), (0, 1, 511)]:
        want = naive_window_sum(walker_store, s, int(t0[s, r]), n, magnitude, window=2)
        np.testing.assert_array_equal(g["delta"][s, r, n], want)


def test_zero_intervention_gives_exactly_zero(tmp_path, walker_npz):
    store = Store(tmp_path / "zero")
    rollout(store, RolloutConfig(env=WALKER, episodes=1, steps=30, seed=1), str(walker_npz))
    intervene(store, InterveneConfig(magnitude=0.0, window=3, repeats=3))
    delta = store.group("intervene")["delta"][:]
    assert delta.shape == (1, 3, 512, 20) and np.all(delta == 0.0)


def test_same_seed_same_arrays_bit_for_bit(tmp_path, walker_store, walker_npz):
    other = Store(tmp_path / "again")
    rollout(other, RolloutConfig(env=WALKER, episodes=2, steps=40, seed=3), str(walker_npz))
    intervene(other, InterveneConfig(window=2, repeats=2, seed=5))
    for step, name in [("rollout", "activations"), ("rollout", "attributes"), ("intervene", "delta"), ("intervene", "t0")]:
        np.testing.assert_array_equal(other.group(step)[name][:], walker_store.group(step)[name][:])


def test_cache_hit_refusal_and_force(tmp_path, walker_npz):
    store = Store(tmp_path / "cache")
    assert rollout(store, RolloutConfig(env=WALKER, episodes=1, steps=20), str(walker_npz)).ran == "new"
    assert rollout(store, RolloutConfig(env=WALKER, episodes=1, steps=20), str(walker_npz)).ran == "cached"
    assert intervene(store, InterveneConfig(window=1, repeats=1)).ran == "new"
    assert intervene(store, InterveneConfig(window=1, repeats=1)).ran == "cached"
    with pytest.raises(XNeuronError, match=r"another config \(window: 1 stored, 2 now\).*force=True"):
        intervene(store, InterveneConfig(window=2, repeats=1))
    with pytest.raises(XNeuronError, match="another config"):
        rollout(store, RolloutConfig(env=WALKER, episodes=2, steps=20), str(walker_npz))
    assert store.has("intervene")  # the refusal kept what was stored
    assert rollout(store, RolloutConfig(env=WALKER, episodes=2, steps=20), str(walker_npz), Runtime(force=True)).ran == "new"
    assert not store.has("intervene") and "intervene" not in store.root  # forced rollout dropped its dependents
    assert store.group("rollout")["activations"].shape[0] == 2


def test_store_refuses_unknown_format(tmp_path, walker_npz):
    store = Store(tmp_path / "fmt")
    store.root.attrs["xneuron_format"] = 99
    with pytest.raises(XNeuronError, match="store format 99"):
        Store(tmp_path / "fmt")


def test_edit_of_one_step_equals_the_window_zero_intervention(tmp_path, walker_npz):
    """An edit on for one step at t0 with e = i is the same experiment as intervene with w = 0."""
    store = Store(tmp_path / "w0")
    rollout(store, RolloutConfig(env=WALKER, episodes=1, steps=30, seed=2), str(walker_npz))
    intervene(store, InterveneConfig(window=0, repeats=1))
    g = store.group("intervene")
    t0, magnitude = int(g["t0"][0, 0]), g.attrs["magnitude"]
    result = edit(store, None, EditConfig(neuron="1:10", value=magnitude, start=t0, duration=1, episodes=1))
    got = np.array(list(result["achieved_change"].values()))
    np.testing.assert_array_equal(got, g["delta"][0, 0, 256 + 10])


@pytest.mark.slow
def test_interrupted_intervene_resumes_to_identical_arrays(tmp_path, walker_npz):
    args = ["--env", WALKER, "--policy", walker_npz, "--episodes", "4", "--steps", "40", "--seed", "0"]
    full, killed = tmp_path / "full", tmp_path / "killed"
    for store in (full, killed):
        cli("rollout", *args, "--store", store, "--workers", "1", check=True)
    cli("intervene", "--store", full, "--window", "2", "--repeats", "2", "--workers", "1", check=True)
    proc = subprocess.Popen(
        [sys.executable, "-m", "xneuron_cli.cli", "intervene", "--store", str(killed), "--window", "2", "--repeats", "2"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ, "XNEURON_TEST_GATE": str(tmp_path / "never")},
    )  # fmt: skip  (the gate holds the last unit back: the kill lands mid-run)
    done_path = killed / "intervene" / "done"
    wait_until_done(done_path, 1, proc, timeout=120)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    finished = zarr.open_array(str(done_path), mode="r")[:]
    assert 1 <= finished.sum() < 8
    with pytest.raises(XNeuronError, match="incomplete; rerun"):
        Store(killed).group("intervene")
    again = cli("intervene", "--store", killed, "--window", "2", "--repeats", "2", check=True)
    assert f"resuming: {int(finished.sum())} of {4 * 2} episode-moments already done" in again.stdout
    for name in ("delta", "t0"):
        np.testing.assert_array_equal(Store(killed).group("intervene")[name][:], Store(full).group("intervene")[name][:])


@pytest.mark.slow
def test_cli_end_to_end_on_ant(tmp_path, ant_npz):
    store = tmp_path / "ant"
    cli("rollout", "--env", "gym:Ant-v4", "--env-kwargs", json.dumps(ANT_KWARGS), "--policy", ant_npz,
        "--episodes", "2", "--steps", "60", "--store", store, "--workers", "1", check=True)  # fmt: skip
    cli("intervene", "--store", store, "--window", "1", "--repeats", "2", "--workers", "1", check=True)
    cli("interpret", "--store", store, check=True)
    neurons = json.loads(cli("interpret", "--store", store, "--json", check=True).stdout)["neurons"]
    assert len(neurons) == 512 and neurons[0]["impact"] >= neurons[-1]["impact"]
    target = tmp_path / "yaw.yaml"
    target.write_text("name: yaw_left\nenv: gym:Ant-v4\ndelta: {ang_vel_z: 0.5}\n")
    located = json.loads(cli("locate", "--store", store, "--target", target, "--top", "3", "--json", check=True).stdout)
    assert located["target"] == "yaw_left" and len(located["candidates"]) == 3
    dists = [c["distance"] for c in located["candidates"]]
    assert dists == sorted(dists) and set(located["candidates"][0]) == {"neuron", "index", "distance", "impact", "preference_factor"}
    result = json.loads(cli("edit", "--store", store, "--target", target, "--max-iterations", "3", "--json", check=True).stdout)
    assert result["tried"][0]["neuron"] == located["candidates"][0]["neuron"] and 1 <= result["iterations"] <= 3
    assert [t["neuron"] for t in result["tried"]] == [c["neuron"] for c in located["candidates"][: len(result["tried"])]]
    assert result["neuron"] in [t["neuron"] for t in result["tried"]] and result["status"] in ("reached", "not_reached")
    assert result["estimate"] > 0 and set(result["achieved_change"]) == set(result["target_change"])
    rerun = cli("edit", "--store", store, "--target", target, "--max-iterations", "3", check=True)
    assert "cache hit" in rerun.stdout


def test_bipedal_walker_branches_by_exact_replay(tmp_path, bipedal_npz):
    store = Store(tmp_path / "biped")
    rollout(store, RolloutConfig(env="gym:BipedalWalker-v3", episodes=1, steps=12, seed=0), str(bipedal_npz))
    intervene(store, InterveneConfig(magnitude=0.0, window=1, repeats=1))
    assert np.all(store.group("intervene")["delta"][:] == 0.0)
    shutil.rmtree(tmp_path / "biped")


def test_walker_interpret_locate_edit(walker_store):
    interpret(walker_store)
    target = Target(name="speed_up", delta={"vel_x": 0.5})
    top3 = locate(walker_store, target, LocateConfig(top=3))
    top5 = locate(walker_store, target, LocateConfig(top=5))
    assert (top3.ran, top5.ran) == ("new", "cached")  # --top only trims the stored ranking
    assert top5["candidates"][:3] == top3["candidates"] and len(top5["candidates"]) == 5
    # the winner minimises the distance over the Eq. 5 candidates, computed here independently
    g = walker_store.group("interpret")
    imp, pf, pref = g["impact"][:], g["preference_factor"][:], g["preference"][:]
    ok = (imp > 0.02 * imp.max()) & (pf > 0.1)
    want = np.zeros(pref.shape[1])
    want[0] = 1.0
    dist = np.where(ok, ((pref - want) ** 2).sum(axis=1), np.inf)
    assert top3["candidates"][0]["index"] == int(np.argmin(dist))
    result = edit(walker_store, target, EditConfig(max_iterations=3, candidates=1))
    assert result["neuron"] == top3["candidates"][0]["neuron"] and 1 <= result["iterations"] <= 3
    assert result["value"] in [h["value"] for h in result["history"]]


def test_a_moved_policy_file_is_named_and_can_be_passed_again(tmp_path, walker_npz):
    original = tmp_path / "walker.npz"
    shutil.copy(walker_npz, original)
    store = Store(tmp_path / "moved")
    rollout(store, RolloutConfig(env=WALKER, episodes=1, steps=12), str(original))
    moved = tmp_path / "elsewhere.npz"
    original.rename(moved)
    with pytest.raises(XNeuronError, match=f"made with, {original}, is gone; pass policy with that file"):
        intervene(store, InterveneConfig(window=1, repeats=1))
    assert intervene(store, InterveneConfig(window=1, repeats=1), Runtime(policy=str(moved), workers=2)).ran == "new"
    assert store.has("intervene")


def test_normalized_and_signed_locate(tmp_path, walker_npz):
    store = Store(tmp_path / "norm")
    rollout(store, RolloutConfig(env=WALKER, episodes=1, steps=30, seed=6), str(walker_npz))
    intervene(store, InterveneConfig(window=1, repeats=2, normalize="std"))
    interpret(store)
    attrs = store.group("rollout")["attributes"][:]
    std = np.nanstd(attrs.reshape(-1, attrs.shape[-1]), axis=0)
    scaled = store.group("intervene")["delta"][:] / np.where(std > 0, std, 1.0)
    effect = scaled.reshape(-1, *scaled.shape[2:]).mean(axis=0)
    want = effect / np.abs(effect).sum(axis=1, keepdims=True)
    np.testing.assert_allclose(store.group("interpret")["preference"][:], want, rtol=1e-12)
    # a target that is exactly the negation of a strong neuron's preference (targets are in raw units)
    g, names = store.group("interpret"), store.group("rollout").attrs["attribute_names"]
    n = int(np.argmax(g["impact"][:] * (g["preference_factor"][:] > 0.1)))
    negated = Target(name="negated", delta=dict(zip(names, (-g["preference"][n] * g["scale"][:]).tolist())))
    plain = locate(store, negated)
    signed = locate(store, Target(name="negated_signed", delta=negated.delta), LocateConfig(signed=True))
    best = signed["candidates"][0]
    assert (best["index"], best["sign"]) == (n, -1) and best["distance"] == pytest.approx(0.0, abs=1e-12)
    assert plain["candidates"][0]["distance"] >= best["distance"] and "sign" not in plain["candidates"][0]
    result = edit(store, Target(name="negated_signed", delta=negated.delta), EditConfig(max_iterations=1, candidates=1))
    assert result["neuron"] == best["neuron"] and result["estimate"] < 0


def test_a_located_set_is_edited_together(walker_store):
    interpret(walker_store)
    target = Target(name="speed_up_set", delta={"vel_x": 0.5})
    located = locate(walker_store, target, LocateConfig(neurons=2))
    members = located["set"]["neurons"]
    assert 1 <= len(members) <= 2 and all(m["coefficient"] > 0 for m in members)
    result = edit(walker_store, target, EditConfig(max_iterations=2))
    assert result["neuron"] == ",".join(m["neuron"] for m in members) and result["estimate"] == 1.0
    magnitude = walker_store.group("intervene").attrs["magnitude"]
    want = {m["neuron"]: result["value"] * magnitude * m["coefficient"] for m in members}
    assert result["edits"] == pytest.approx(want)


def recorded(env_spec: str, kwargs: dict, policy: str, seed: int, steps: int):
    """One recorded episode as ``intervene_moment`` reads a rollout group (episode 0)."""
    env, pol = open_pair(env_spec, kwargs, policy)
    rec = run_episode(env, pol, seed, steps)
    keys = ("actions", "observations", "attributes")
    return env, pol, {"episode_seeds": [seed], **{k: rec[k][None] for k in keys}}, rec


def test_lockstep_equals_one_branch_at_a_time_on_ant_with_contact_forces(ant_npz):
    """Ant-v4's observation reads cfrc_ext (mj_rnePostConstraint): step 2's action depends on it."""
    env, pol, roll, rec = recorded("gym:Ant-v4", ANT_KWARGS, str(ant_npz), 11, 30)
    magnitude = 10 * float(np.nanmean(np.abs(rec["activations"])))
    together = intervene_moment(env, pol, roll, 0, 20, magnitude, 1, lockstep=True)
    alone = intervene_moment(env, pol, roll, 0, 20, magnitude, 1, lockstep=False)
    assert np.abs(alone).max() > 0  # the interventions did something
    np.testing.assert_array_equal(together, alone)


def test_lockstep_branches_that_end_hold_and_do_not_depend_on_threads(monkeypatch):
    """This walker (the first bundled walker2d-forward, kept as a test file) falls in this episode (the step is found
    here: it differs between CPUs): branches from 4 steps before the fall end inside the window."""
    env, pol, roll, rec = recorded(WALKER, {}, FALLING_WALKER, episode_seed(0, 1), FALL_WITHIN)
    assert rec["length"] < FALL_WITHIN, "this walker was expected to fall in this episode"
    start = int(rec["length"]) - 5
    snap = replay(env, roll["episode_seeds"][0], rec["actions"], rec["observations"], start, {start})[start]
    offsets = np.zeros((24, pol.n_neurons), np.float32)
    offsets[np.arange(1, 24), np.arange(1, 24) * 21] = np.linspace(-20, 20, 23)
    got = branches(env, pol, snap, Edit(offsets), 8).attributes
    ended = 0
    for row, offset in enumerate(offsets):
        want, _, was_ended = branch(env, pol, snap, Edit(offset), 8)
        np.testing.assert_array_equal(got[row], want)
        ended += was_ended
    assert ended >= 1 and np.array_equal(got[0, 4:], np.repeat(got[0, 4:5], 4, axis=0))  # row 0 is the recording: it ends at its step 4
    for threads in ("1", "3"):
        monkeypatch.setenv("XNEURON_THREADS", threads)
        other, pol_other = open_pair(WALKER, {}, FALLING_WALKER)
        np.testing.assert_array_equal(branches(other, pol_other, snap, Edit(offsets), 8).attributes, got)


@pytest.mark.parametrize("env_id, kwargs", [("Ant-v4", ANT_KWARGS), ("Ant-v5", {}), ("Walker2d-v5", {}), ("Hopper-v5", {}), ("HalfCheetah-v5", {})])
def test_lockstep_termination_rule_is_what_gymnasium_step_returns(env_id, kwargs):
    """Lockstep skips gymnasium's reward/info code and calls the env's own termination rule instead."""
    gym_env = make_gym(env_id, kwargs)
    rule = termination_rule(gym_env)
    assert rule is not None
    gym_env.reset(seed=0)
    gym_env.action_space.seed(0)
    seen = []
    for k in range(30):
        if k == 15:  # lift and turn the body: unhealthy for every env that has a health rule
            gym_env.set_state(gym_env.data.qpos + 3.0, gym_env.data.qvel)
        _, _, terminated, _, _ = gym_env.step(gym_env.action_space.sample())
        assert rule(gym_env) == terminated
        seen.append(terminated)
    assert any(seen) == (env_id != "HalfCheetah-v5")


def test_the_test_nudge_moves_every_initial_position_by_the_amount_asked(monkeypatch):
    """``XNEURON_NUDGE`` (for the second, another-CPU pass of CI) shifts the reset's qpos and nothing else: the
    observation is the nudged state's, and the same nudge gives the same state again."""
    monkeypatch.delenv("XNEURON_NUDGE", raising=False)  # the other-CPU pass sets its own nudge for every test
    env, _ = open_pair(WALKER, {}, FALLING_WALKER)
    plain = env.reset(3)
    qpos, qvel = env.data.qpos.copy(), env.data.qvel.copy()
    monkeypatch.setenv("XNEURON_NUDGE", "1e-9")
    nudged = env.reset(3)
    np.testing.assert_allclose(env.data.qpos - qpos, 1e-9, rtol=1e-3)
    np.testing.assert_array_equal(env.data.qvel, qvel)
    np.testing.assert_array_equal(nudged, np.asarray(env.env.unwrapped._get_obs(), np.float32))
    assert not np.array_equal(nudged, plain)
    np.testing.assert_array_equal(env.reset(3), nudged)
