"""`xneuron train` on short real runs: reproducible weights, a small actor-only zip the pipeline accepts, bad input."""

from __future__ import annotations

import pytest
import torch
from helpers import TARGETS, cli, messages

from xneuron_cli.config import EditConfig, InterveneConfig, LocateConfig, RolloutConfig, load_target
from xneuron_cli.method.edit import edit
from xneuron_cli.method.interpret import interpret
from xneuron_cli.method.intervene import intervene
from xneuron_cli.method.locate import locate
from xneuron_cli.method.rollout import rollout
from xneuron_cli.store import Store
from xneuron_cli.training.locomotion import train

CHEETAH = "gym:HalfCheetah-v5"
SHORT = {"eval_every": 150, "eval_episodes": 1, "final_episodes": 1}


def weights(path) -> dict[str, torch.Tensor]:
    from stable_baselines3.common.save_util import load_from_zip_file

    return load_from_zip_file(str(path), device="cpu", print_system_info=False)[1]["policy"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Three 300-step SAC runs (gradient steps from step 100 on): seed 3 twice, seed 4 once."""
    tmp = tmp_path_factory.mktemp("train")
    return {
        name: (tmp / f"{name}.zip", train(CHEETAH, "sac", 300, tmp / f"{name}.zip", seed=seed, **SHORT))
        for name, seed in (("a", 3), ("b", 3), ("c", 4))
    }


@pytest.mark.slow
def test_same_seed_same_weights_other_seed_other_weights(runs):
    a, b, c = (weights(runs[k][0]) for k in "abc")
    assert a.keys() == b.keys() and not any(k.startswith("critic") for k in a)  # actor only
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)
    returns = {k: [e["returns"] for e in runs[k][1]["evaluations"]] for k in "ab"}
    assert returns["a"] == returns["b"]


@pytest.mark.slow
def test_report_and_the_file_are_what_was_evaluated(runs):
    path, report = runs["a"]
    assert report["steps"] == 300 and [e["steps"] for e in report["evaluations"]] == [150, 300]
    best = max(report["evaluations"], key=lambda e: e["mean_return"])
    assert report["best"] == best and best["best"]
    # the final figure is measured on the saved file through the pipeline's loader: same seed, same return
    assert report["evaluation"]["returns"][0] == best["returns"][0]
    assert path.stat().st_size < 2_000_000 and (path.parent / "a.checkpoints" / "last.zip").exists()


def test_trained_policy_runs_through_the_pipeline(runs, tmp_path):
    store = Store(tmp_path / "run")
    rollout(store, RolloutConfig(env=CHEETAH, episodes=1, steps=40, seed=0), str(runs["a"][0]))
    intervene(store, InterveneConfig(window=1, repeats=1))
    interpret(store)
    target = load_target(TARGETS / "speed_up.yaml")
    located = locate(store, target, LocateConfig(top=3))
    result = edit(store, target, EditConfig(max_iterations=2))
    assert store.group("rollout")["activations"].shape == (1, 40, 512)
    assert result["tried"][0]["neuron"] == located["candidates"][0]["neuron"] and 1 <= result["iterations"] <= 2


@pytest.mark.slow
def test_cli_train_prints_evaluations_and_writes_a_loadable_ppo_policy(tmp_path):
    out = tmp_path / "ppo.zip"
    proc = cli("train", "--env", CHEETAH, "--algo", "ppo", "--steps", "128", "--eval-every", "64", "--eval-episodes", "1",
               "--out", out, check=True)  # fmt: skip
    assert proc.stdout.count("eval @") == 2 and "train: done" in proc.stdout
    listed = cli("policies", out, "--env", CHEETAH, check=True)
    assert "512 neurons (256 + 256)" in listed.stdout


def test_width_sets_the_actors_hidden_layers_and_leaves_the_critics(tmp_path):
    out = tmp_path / "wide.zip"
    report = train(CHEETAH, "sac", 120, out, width=48, **SHORT)
    listed = cli("policies", out, "--env", CHEETAH, check=True)
    assert "96 neurons (48 + 48)" in listed.stdout and report["hidden"] == "2x48 tanh"
    full = weights(tmp_path / "wide.checkpoints" / "last.zip")
    assert full["actor.latent_pi.0.weight"].shape == (48, 17) and full["critic.qf0.0.weight"].shape == (256, 17 + 6)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env", "gym:NoSuchEnv-v0", "--algo", "sac", "--steps", "10"], "cannot make gymnasium env 'NoSuchEnv-v0'"),
        (["--env", CHEETAH, "--algo", "dqn", "--steps", "10"], "Invalid value for '--algo': 'dqn' is not one of 'ppo', 'sac'"),
        (["--env", CHEETAH, "--algo", "sac", "--steps", "0"], "--steps must be > 0"),
        (["--env", "gym:CartPole-v1", "--algo", "ppo", "--steps", "10"], "Discrete action space"),
        (["--env", "gym:Walker2d-v5", "--algo", "sac", "--steps", "10", "--env-kwargs", '{"nope": 1}'], "bad --env-kwargs"),
    ],
)
def test_bad_train_input_gets_one_line(tmp_path, args, message):
    proc = cli("train", *args, "--out", tmp_path / "p.zip")
    lines = messages(proc.stderr)
    usage = "Invalid value" in message  # a bad choice is a usage error: exit 2, as click gives
    assert proc.returncode == (2 if usage else 1) and len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert message in lines[0] and "Traceback" not in proc.stderr
    assert not (tmp_path / "p.zip").exists()


def test_resume_continues_from_the_checkpoint(runs, tmp_path):
    import shutil

    src, _ = runs["a"]
    for suffix in (".zip", ".json"):
        shutil.copy(src.with_suffix(suffix), tmp_path / f"a{suffix}")
    shutil.copytree(src.with_suffix(".checkpoints"), tmp_path / "a.checkpoints")
    report = train(CHEETAH, "sac", 150, tmp_path / "a.zip", seed=3, resume=tmp_path / "a.checkpoints", **SHORT)
    assert report["steps"] == 450 and [e["steps"] for e in report["evaluations"]] == [150, 300, 450]
    best = max(report["evaluations"], key=lambda e: e["mean_return"])
    assert report["best"] == best and report["evaluation"]["returns"][0] == best["returns"][0]


@pytest.mark.slow
def test_resume_with_another_seed_diverges_and_with_the_same_seed_repeats(runs, tmp_path):
    """Two continuations of one checkpoint: the same seed gives the same weights, another seed others."""
    import shutil

    src, _ = runs["a"]
    out = {}
    for name, seed in (("same1", 3), ("same2", 3), ("other", 5)):
        shutil.copytree(src.with_suffix(".checkpoints"), tmp_path / f"{name}.checkpoints")
        train(CHEETAH, "sac", 150, tmp_path / f"{name}.zip", seed=seed, resume=tmp_path / f"{name}.checkpoints", **SHORT)
        out[name] = weights(tmp_path / f"{name}.zip")
    assert all(torch.equal(out["same1"][k], out["same2"][k]) for k in out["same1"])
    assert not all(torch.equal(out["same1"][k], out["other"][k]) for k in out["same1"])
