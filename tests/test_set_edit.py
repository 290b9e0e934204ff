"""A located set of two neurons edited together, through every consumer of an edit: ``edit --json``, ``edit --video``
and ``commands --from-edits`` (then ``play``). Each must apply the edit that was tuned: every member with its own
value (``edits``), not the set's common scale on its first neuron."""

from __future__ import annotations

import json

import imageio.v2 as imageio
import numpy as np
import pytest
from helpers import cli

from xneuron_cli.commands.files import load_commands
from xneuron_cli.config import InterveneConfig, RolloutConfig
from xneuron_cli.method.interpret import interpret
from xneuron_cli.method.intervene import intervene
from xneuron_cli.method.rollout import rollout
from xneuron_cli.outputs.video import edit_frames
from xneuron_cli.sim.branching import Edit, branch
from xneuron_cli.sim.pair import open_from_store
from xneuron_cli.sim.snapshots import moment_snapshot
from xneuron_cli.store import Store

START, DURATION = 20, 10


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """turn_left located as a set of two neurons (``locate --neurons 2``) and edited by the CLI, filmed."""
    tmp = tmp_path_factory.mktemp("set-edit")
    store = tmp / "run"
    run = Store(store)  # the steps before locate through the library: the CLI is tested on locate and edit
    rollout(run, RolloutConfig(env="metadrive-like", episodes=2, steps=60), "metadrive-like")
    intervene(run, InterveneConfig(window=1, repeats=2))
    interpret(run)
    located = json.loads(cli("locate", "--store", store, "--target", "turn_left", "--neurons", "2", "--json", check=True).stdout)
    video = tmp / "edit.mp4"
    proc = cli("edit", "--store", store, "--target", "turn_left", "--start", START, "--duration", DURATION, "--heldout", "1",
               "--max-iterations", "3", "--json", "--video", video, check=True)  # fmt: skip
    return Store(store), located["set"]["neurons"], json.loads(proc.stdout), video


def test_edit_json_gives_each_member_of_the_set_its_own_value(pair):
    store, members, result, _ = pair
    assert len(members) == 2 and result["neuron"] == ",".join(m["neuron"] for m in members)
    magnitude = store.group("intervene").attrs["magnitude"]
    assert result["edits"] == pytest.approx({m["neuron"]: result["value"] * magnitude * m["coefficient"] for m in members})
    assert list(result["edits"].values()) != [result["value"]] * 2  # the common scale is not any member's value
    assert store.group("edit/turn_left").attrs["result"]["edits"] == result["edits"]


def test_edit_video_films_the_tuned_set_edit(pair):
    store, members, result, video = pair
    group = store.group("edit/turn_left")
    context = group.attrs["result"]["context"]
    assert len(imageio.mimread(video)) == context["before"] + DURATION + context["after"]
    env, policy = open_from_store(store, render=True)
    try:
        frames, attrs = edit_frames(store, "edit/turn_left", env, policy)
    finally:
        env.close()
    assert len(frames) == context["before"] + DURATION + context["after"]
    # the filmed branch is the edit that was tuned and stored, bit for bit
    np.testing.assert_array_equal(attrs, group["context_edited"][0, context["before"] :])
    # the set's common scale added to its first neuron alone (what the video used to film) is another edit
    env, policy = open_from_store(store)
    try:
        first = np.zeros(policy.n_neurons, np.float32)
        first[members[0]["index"]] = result["value"]
        snapshot = moment_snapshot(env, store.group("rollout"), 0, START)
        other = branch(env, policy, snapshot, Edit(first, None, DURATION), DURATION).attributes
    finally:
        env.close()
    assert not np.array_equal(other, group["trace_edited"][0])


def test_commands_from_the_set_edit_apply_every_member_and_a_play_repeats_the_edit(pair, tmp_path):
    store, _, result, _ = pair
    commands_file = tmp_path / "commands.yaml"
    cli("commands", "--store", store.path, "--from-edits", "turn_left", "--out", commands_file, check=True)
    command = load_commands(commands_file).commands["turn_left"]
    assert {e.neuron: e.value for e in command.edits} == result["edits"] and {e.mode for e in command.edits} == {"add"}
    assert command.hold == DURATION
    # played over the edit's window on the rollout's episode 0 (the edit's first tuning episode), the command is the edit
    script = tmp_path / "script.yaml"
    script.write_text(f"- {{command: turn_left, start: {START}}}\n")
    cli("play", "--policy", "metadrive-like", "--commands", commands_file, "--script", script, "--steps", START + DURATION,
        "--record", tmp_path / "play.json", check=True)  # fmt: skip
    traces = np.load(tmp_path / "play.npz")
    window = slice(START, START + DURATION)
    assert list(traces["edit_neurons"]) == list(result["edits"])
    np.testing.assert_array_equal(traces["edits"][window], np.tile(np.float32(list(result["edits"].values())), (DURATION, 1)))
    np.testing.assert_array_equal(traces["attributes"][window], store.group("edit/turn_left")["trace_edited"][0])
