"""Screening before branching (``intervene --screen K``): its parts against independent computations, and a screened
store against the full intervention of the same rollout."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch
from scipy.stats import spearmanr

from xneuron_cli.config import InterveneConfig, LocateConfig, RolloutConfig, Target
from xneuron_cli.envs.base import attribute_change
from xneuron_cli.method.effects import effect, impact
from xneuron_cli.method.interpret import interpret
from xneuron_cli.method.intervene import intervene
from xneuron_cli.method.locate import locate
from xneuron_cli.method.rollout import rollout
from xneuron_cli.policies import Policy
from xneuron_cli.method.screen import action_changes, action_sensitivity, choose, pushes, quality, spearman
from xneuron_cli.sim.branching import Edit, branch, branches
from xneuron_cli.sim.pair import open_from_store
from xneuron_cli.sim.snapshots import moment_snapshot
from xneuron_cli.store import Store
from xneuron_cli.store.records import InterveneInfo, RolloutInfo

CHEETAH = "gym:HalfCheetah-v5"
SCREEN = InterveneConfig(window=1, repeats=2, screen=24, screen_per_direction=1, screen_check=16)


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    """One rollout, intervened in full and screened (two copies of the same store)."""
    tmp = tmp_path_factory.mktemp("screen")
    full = Store(tmp / "full")
    rollout(full, RolloutConfig(env=CHEETAH, episodes=2, steps=40, seed=0), "halfcheetah-forward")
    shutil.copytree(full.path, tmp / "screened")
    screened = Store(tmp / "screened")
    intervene(full, InterveneConfig(window=1, repeats=2))
    intervene(screened, SCREEN)
    return full, screened


def test_action_changes_are_the_edited_policys_own_actions(stores):
    full, _ = stores
    env, policy = open_from_store(full)
    obs = full.read("rollout", "observations")[0, 7].copy()
    da = action_changes(policy, obs, 8.0)
    assert da.shape == (policy.n_neurons, env.action_low.size)
    for n in (0, 5, 300, 511):  # one forward each, as a single observation: the same numbers
        offset = np.zeros(policy.n_neurons, np.float32)
        offset[n] = 8.0
        expected = policy.act(obs, offset)[0].astype(np.float64) - policy.act(obs)[0].astype(np.float64)
        np.testing.assert_allclose(da[n], expected, rtol=0, atol=1e-5)  # rank-one updates round a little otherwise
    assert np.abs(da).max() > 0.01  # the interventions do move the action
    env.close()


def test_action_sensitivity_is_the_central_difference_of_single_branches(stores):
    full, _ = stores
    env, policy = open_from_store(full)
    rolled = full.group("rollout")
    snapshot = moment_snapshot(env, rolled, 1, 10)
    baseline = rolled["attributes"][1, 10:12]
    eps = np.array([0.05, 0.1, 0.02, 0.05, 0.07, 0.03])
    sens = action_sensitivity(env, policy, snapshot, baseline, 1, eps)
    for k in (0, 4):  # by hand: one branch pushed up, one down, on the one-branch path
        push = np.zeros(6, np.float32)
        push[k] = eps[k]
        up = attribute_change(branch(env, policy, snapshot, Edit(action=push), 2).attributes, baseline, env.attribute_names).sum(axis=0)
        down = attribute_change(branch(env, policy, snapshot, Edit(action=-push), 2).attributes, baseline, env.attribute_names).sum(axis=0)
        np.testing.assert_allclose(sens[:, k], (up - down) / (2 * eps[k]), rtol=1e-6, atol=1e-9)
    # a zero push replays the recording: no change at all
    still = branches(env, policy, snapshot, Edit(action=np.zeros((2, 6), np.float32)), 2).attributes
    assert not attribute_change(still, baseline, env.attribute_names).any()
    assert np.all(pushes(np.zeros((4, 3))) == 1e-3)
    env.close()


def test_screened_store_branches_its_chosen_neurons_exactly_and_no_others(stores):
    full, screened = stores
    info = InterveneInfo.read(screened)
    assert len(info.screen_checked) == 16 and not set(info.screen_kept) & set(info.screen_checked)
    delta, exact = screened.read("intervene", "delta"), full.read("intervene", "delta")
    np.testing.assert_array_equal(delta[:, :, info.branched], exact[:, :, info.branched])  # bit for bit
    others = np.setdiff1d(np.arange(512), info.branched)
    assert np.isnan(delta[:, :, others]).all()
    # the kept ones are the screen's top 24 by estimated I_n and, for each attribute and sign, the nearest neuron to
    # changing it alone among Eq. 5's pool: recomputed here from the stored screen, by brute force
    e = effect(screened.read("intervene", "screen"))
    estimate = np.sqrt((e**2).sum(axis=1))
    p = e / np.abs(e).sum(axis=1, keepdims=True)
    a = np.abs(p)
    pf = 1 + (a * np.log(np.where(a > 0, a, 1))).sum(axis=1) / np.log(e.shape[1])
    pool = np.flatnonzero((estimate > 0.02 * estimate.max()) & (pf > 0.1))
    nearest = {int(pool[np.argmin(((p[pool] - s * np.eye(e.shape[1])[m]) ** 2).sum(axis=1))]) for m in range(e.shape[1]) for s in (1, -1)}
    assert info.screen_kept == sorted(set(np.argsort(-estimate, kind="stable")[:24].tolist()) | nearest)
    assert 24 < len(info.screen_kept) <= 24 + 2 * e.shape[1]
    # its quality figures, recomputed: scipy's rank correlation over the branched neurons
    exact_impact = impact(effect(exact))
    rho = spearmanr(estimate[info.branched], exact_impact[info.branched])[0]
    assert info.screen_quality["spearman"] == pytest.approx(rho, abs=1e-12) and rho > 0.5
    assert "screen" in screened.group("intervene").attrs["config"] and "screen" not in full.group("intervene").attrs["config"]


def test_interpret_and_locate_see_only_the_branched_neurons(stores):
    full, screened = stores
    interpret(screened)
    interpret(full)
    info = InterveneInfo.read(screened)
    screened_impact, full_impact = screened.read("interpret", "impact"), full.read("interpret", "impact")
    others = np.setdiff1d(np.arange(512), info.branched)
    assert (screened_impact[others] == 0).all()
    np.testing.assert_allclose(screened_impact[info.branched], full_impact[info.branched], rtol=1e-12)
    ranked = locate(screened, Target(name="speed_up", delta={"vel_x": 1.0}), LocateConfig(top=5))
    assert {c["index"] for c in ranked.candidates} <= set(info.branched)
    assert any(note.startswith(f"the intervention was screened: {len(info.branched)} of 512 neurons were branched") for note in screened.notes)


def test_spearman_and_choose_by_hand():
    x, y = np.array([1.0, 2.0, 2.0, 5.0, 3.0]), np.array([2.0, 1.0, 4.0, 4.0, 3.0])
    assert spearman(x, y) == pytest.approx(spearmanr(x, y)[0], abs=1e-12)
    kept, sample = choose(np.array([[0.5, 0], [3.0, 0], [0, 1.0], [0, -3.0], [0.1, 0], [2.0, 0]]), 3, 0, 2, seed=0)
    assert kept.tolist() == [1, 3, 5] and len(sample) == 2 and set(sample) <= {0, 2, 4}
    got = quality(np.arange(6.0), np.array([0, 9, 1, 8, 7, 2.0]), np.array([1, 3]), np.array([0, 4]), top=2)
    # the 2nd largest kept exact I_n is 8: of the two checked (0, 7), none is above it; nothing missed
    assert got["missed"] == 0 and got["top_recall"] == 1.0
    got = quality(np.arange(6.0), np.array([0, 9, 1, 6, 7, 2.0]), np.array([1, 3]), np.array([0, 4]), top=2)
    assert got["missed"] == 1 and got["missed_estimate"] == 2.0 and got["top_recall"] == pytest.approx(0.5)
    # a target keeps its own nearest neurons: (3, 1) wants both attributes up in that ratio, as neuron 4 alone does
    e = np.array([[0.5, 0], [3.0, 0], [0, 1.0], [0, -3.0], [0.6, 0.2], [2.0, 0]])
    plain, _ = choose(e, 1, 0, 0, seed=0)
    aimed, _ = choose(e, 1, 0, 0, seed=0, targets=np.array([[3.0, 1.0], [0.0, -2.0]]), per_target=1)
    assert plain.tolist() == [1] and aimed.tolist() == [1, 3, 4]  # 3: the nearest to lowering the second alone
    unchecked = quality(np.arange(6.0), np.array([0, 9, 1, 6, 7, 2.0]), [1, 3, 4], [], top=2)  # --screen-check 0
    assert unchecked["checked"] == 0 and unchecked["missed"] == 0 and unchecked["top_recall"] == 1.0
    assert unchecked["spearman"] == pytest.approx(spearmanr([1, 3, 4], [9, 6, 7])[0])


def test_cli_screens_and_says_what_it_branched(stores, tmp_path):
    from helpers import cli

    full, _ = stores
    shutil.copytree(full.path / "rollout", tmp_path / "s" / "rollout")
    shutil.copy(full.path / "zarr.json", tmp_path / "s" / "zarr.json")
    done = cli("intervene", "--store", tmp_path / "s", "--window", "1", "--repeats", "2", "--screen", "8",
               "--screen-per-direction", "0", "--screen-check", "4", check=True)  # fmt: skip
    assert "screen: branched 8 (its top 8 by I_n and the first 0 for each attribute and sign) and 4 others at random of 512" in done.stdout
    again = cli("interpret", "--store", tmp_path / "s", check=True)
    assert "note: the intervention was screened: 12 of 512 neurons were branched (8 kept by the screen and 4 at random)" in again.stdout
    bad = cli("intervene", "--store", tmp_path / "s", "--screen", "0", "--force")
    assert bad.returncode != 0 and "--screen" in bad.stderr and "Traceback" not in bad.stderr
    aimed = cli("intervene", "--store", tmp_path / "s", "--window", "1", "--repeats", "2", "--screen", "8", "--screen-per-direction", "0",
                "--screen-check", "4", "--screen-target", "speed_up", "--screen-target", "stop", "--screen-per-target", "3", "--force", check=True)  # fmt: skip
    assert "and the first 3 for each of 2 targets" in aimed.stdout
    info = InterveneInfo.read(Store(tmp_path / "s"))
    e = effect(Store(tmp_path / "s").read("intervene", "screen"))
    speed = RolloutInfo.read(Store(tmp_path / "s")).attribute_names.index("speed")
    p = e / np.abs(e).sum(axis=1, keepdims=True)
    for sign in (1, -1):  # each target's 3 nearest among Eq. 5's pool, recomputed by hand, were branched
        pool = np.flatnonzero(np.sqrt((e**2).sum(axis=1)) > 0.02 * np.sqrt((e**2).sum(axis=1)).max())
        a = np.abs(p[pool])
        pool = pool[1 + (a * np.log(np.where(a > 0, a, 1))).sum(axis=1) / np.log(e.shape[1]) > 0.1]
        want = np.eye(e.shape[1])[speed] * sign
        assert set(pool[np.argsort(((p[pool] - want) ** 2).sum(axis=1), kind="stable")[:3]]) <= set(info.screen_kept)
    assert Store(tmp_path / "s").group("intervene").attrs["config"]["screen_targets"] == {"speed_up": {"speed": 1.0}, "stop": {"speed": -1.0}}
    (tmp_path / "fly.yaml").write_text("name: fly\ndelta: {wings: 1.0}\n")
    unknown = cli("intervene", "--store", tmp_path / "s", "--screen", "8", "--screen-target", tmp_path / "fly.yaml", "--force")
    assert unknown.returncode != 0 and "unknown attribute 'wings'" in unknown.stderr and "Traceback" not in unknown.stderr
    assert InterveneInfo.read(Store(tmp_path / "s")).screen_kept == info.screen_kept  # the refused run lost nothing


@pytest.mark.parametrize("activation, squashed", [(torch.nn.Tanh, True), (torch.nn.ReLU, False)])
def test_offset_actions_by_rank_one_updates_are_the_hooked_forwards(activation, squashed):
    """Every row of ``offset_actions`` (the fast path on a plain MLP) is, to float32 rounding, ``act`` with that one
    neuron offset; inside an ``edited`` block it takes the hooked path and still agrees."""
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(5, 16), activation(), torch.nn.Linear(16, 12), activation(), torch.nn.Linear(12, 3))
    policy = Policy.from_module(net, -np.ones(3), np.ones(3), squashed=squashed)
    obs = np.random.default_rng(0).normal(size=5).astype(np.float32)
    got = policy.offset_actions(obs, 2.5)
    assert policy._chain_tail is not False  # the fast path was taken
    by_hand = np.stack([policy.act(obs, 2.5 * np.eye(28, dtype=np.float32)[n])[0] for n in range(28)])
    np.testing.assert_allclose(got, by_hand, rtol=0, atol=1e-6)
    assert np.abs(got - policy.act(obs)[0]).max() > 0.01
    with policy.edited({"0:3": 1.0}):
        inside = policy.offset_actions(obs, 2.5)
        expected = np.stack([policy.act(obs, 2.5 * np.eye(28, dtype=np.float32)[n])[0] for n in range(28)])
    np.testing.assert_allclose(inside, expected, rtol=0, atol=1e-6)
    policy.close()


@pytest.mark.slow
def test_a_screened_run_killed_in_its_screen_resumes_to_the_uninterrupted_arrays(stores, tmp_path):
    """SIGKILL while the screen runs (the test gate holds its last moment back), then a plain rerun: the screen, the
    neurons it keeps and their exact deltas are the uninterrupted screened run's, bit for bit."""
    import os
    import signal
    import subprocess
    import sys

    import zarr
    from helpers import cli, wait_until_done

    from xneuron_cli.errors import XNeuronError

    full, screened = stores
    killed = tmp_path / "killed"
    shutil.copytree(full.path / "rollout", killed / "rollout")
    shutil.copy(full.path / "zarr.json", killed / "zarr.json")
    flags = ["--window", "1", "--repeats", "2", "--screen", "24", "--screen-per-direction", "1", "--screen-check", "16"]
    proc = subprocess.Popen([sys.executable, "-m", "xneuron_cli.cli", "intervene", "--store", str(killed), *flags],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "XNEURON_TEST_GATE": str(tmp_path / "never")})  # fmt: skip
    wait_until_done(killed / "intervene" / "screen_done", 1, proc, timeout=120)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    screened_so_far = zarr.open_array(str(killed / "intervene" / "screen_done"), mode="r")[:]
    assert 1 <= screened_so_far.sum() < screened_so_far.size
    assert not zarr.open_array(str(killed / "intervene" / "done"), mode="r")[:].any()  # no exact branch ran yet
    with pytest.raises(XNeuronError, match="incomplete; rerun"):
        Store(killed).group("intervene")
    again = cli("intervene", "--store", killed, *flags, check=True)
    assert "resuming" in again.stdout
    got, want = Store(killed), screened
    assert InterveneInfo.read(got).screen_kept == InterveneInfo.read(want).screen_kept
    assert InterveneInfo.read(got).screen_checked == InterveneInfo.read(want).screen_checked
    for name in ("screen", "delta", "t0"):
        np.testing.assert_array_equal(got.read("intervene", name), want.read("intervene", name))
