"""CommandedEnv: a gymnasium env whose actions are neuron-edit commands, on the real driving env."""

import numpy as np
import pytest

from xneuron_cli.commands.gym_env import CommandedEnv
from xneuron_cli.commands.files import CommandsFile
from xneuron_cli.errors import XNeuronError
from xneuron_cli.method.rollout import episode_seed, run_episode
from xneuron_cli.sim.pair import open_pair

# turn_left as `make demo` locates and fine-tunes it on the bundled policy (docs/method.md)
COMMANDS = CommandsFile(commands={"turn_left": {"key": "left", "edits": [{"neuron": "0:87", "value": 7.634}]}})


def run(env: CommandedEnv, seed: int, choose) -> tuple[np.ndarray, np.ndarray]:
    obs, _ = env.reset(seed=seed)
    observations, yaw = [obs], []
    for t in range(60):
        obs, _, terminated, _, info = env.step(choose(t))
        observations.append(obs)
        yaw.append(info["attributes"]["yaw_rate"])
        assert info["command"] == ("turn_left" if choose(t) else None) and not terminated
    return np.array(observations), np.array(yaw)


def test_no_command_is_the_plain_policy_and_a_command_turns_the_car():
    env = CommandedEnv("metadrive-like", "metadrive-like", COMMANDS)
    assert env.action_space.n == 2 and env.command_names == ["none", "turn_left"]
    seed = episode_seed(0, 0)
    plain_obs, plain_yaw = run(env, seed, lambda t: 0)
    sim, policy = open_pair("metadrive-like", {}, "metadrive-like")
    recorded = run_episode(sim, policy, seed, 60)
    np.testing.assert_array_equal(plain_obs[:60], recorded["observations"])  # bit for bit
    edited_obs, edited_yaw = run(env, seed, lambda t: int(30 <= t < 40))
    np.testing.assert_array_equal(edited_obs[:31], plain_obs[:31])  # nothing changes before the command
    assert (edited_yaw[30:40] - plain_yaw[30:40]).mean() > 0.05  # rad/s to the left while it is on
    with pytest.raises(ValueError, match="not a command"):
        env.step(2)
    env.close()


def test_it_is_a_valid_gymnasium_env():
    from gymnasium.utils.env_checker import check_env

    env = CommandedEnv("metadrive-like", "metadrive-like", COMMANDS)
    check_env(env, skip_render_check=True)
    env.close()


def test_commands_for_neurons_the_policy_lacks_are_refused():
    bad = CommandsFile(commands={"x": {"key": "a", "edits": [{"neuron": "5:0", "value": 1.0}]}})
    with pytest.raises(XNeuronError, match="command x: neuron '5:0' does not exist"):
        CommandedEnv("metadrive-like", "metadrive-like", bad)


def test_the_example_runs():
    import subprocess
    import sys

    from helpers import ROOT

    proc = subprocess.run([sys.executable, str(ROOT / "examples" / "commanded_env.py")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "step  55  command turn_left" in proc.stdout and "step  60  command -" in proc.stdout


@pytest.mark.slow
def test_scripted_play_video_changes_nothing_it_records(tmp_path):
    import imageio.v2 as imageio

    from helpers import ROOT, cli
    from xneuron_cli.commands.files import save_commands

    commands = tmp_path / "commands.yaml"
    save_commands(COMMANDS, commands)
    script = ROOT / "examples" / "scripts" / "left-50-60.yaml"
    args = ["play", "--env", "metadrive-like", "--policy", "metadrive-like", "--commands", commands, "--script", script, "--steps", "64"]
    cli(*args, "--record", tmp_path / "plain.json", check=True)
    shown = cli(*args, "--record", tmp_path / "filmed.json", "--video", tmp_path / "play.mp4", check=True)
    assert "wrote" in shown.stdout and (tmp_path / "play.mp4").stat().st_size > 10_000
    assert (tmp_path / "plain.npz").read_bytes() == (tmp_path / "filmed.npz").read_bytes()
    with imageio.get_reader(tmp_path / "play.mp4") as reader:
        assert reader.count_frames() == 64
    refused = cli("play", "--env", "metadrive-like", "--policy", "metadrive-like", "--commands", commands, "--video", tmp_path / "x.mp4")
    assert refused.returncode == 1 and refused.stderr.strip() == "error: --video needs --script (a live play is already on screen)"
