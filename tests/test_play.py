"""`xneuron play`: commands from located edits steer the real policy, scripted, by keyboard, and reproducibly.

The driving commands are real: a small store is run through rollout, intervene, interpret, locate and
edit, and `xneuron commands` turns its edits into the commands file the plays use.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from helpers import TARGETS, cli
from xneuron_cli.config import EditConfig, InterveneConfig, RolloutConfig, load_target
from xneuron_cli.commands.files import load_commands
from xneuron_cli.method.edit import edit
from xneuron_cli.method.interpret import interpret
from xneuron_cli.method.intervene import intervene
from xneuron_cli.method.locate import locate
from xneuron_cli.commands.play import LivePlayer, Setup, play_script
from xneuron_cli.method.rollout import rollout
from xneuron_cli.store import Store

DRIVE = "metadrive-like"
TIMES = ("started", "finished")  # the only record fields (with each command's wall time) that vary between plays


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> tuple[Store, Path]:
    """A small store with fine-tuned turn_left / turn_right edits, and the commands file made from it by the CLI."""
    tmp = tmp_path_factory.mktemp("play")
    store = Store(tmp / "run", create=True)
    rollout(store, RolloutConfig(env=DRIVE, episodes=2, steps=60, seed=0), DRIVE)
    intervene(store, InterveneConfig(window=1, repeats=2))
    interpret(store)
    for name in ("turn_left", "turn_right"):
        target = load_target(TARGETS / f"{name}.yaml")
        locate(store, target)
        edit(store, target, EditConfig(episodes=2, max_iterations=6))
    out = tmp / "commands.yaml"
    proc = cli("commands", "--store", store.path, "--from-edits", "turn_left", "turn_right", "--out", out, check=True)
    assert "[left] turn_left" in proc.stdout
    return store, out


def script(tmp: Path, name: str, entries: list[dict]) -> Path:
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(entries))
    return path


def play(commands: Path, tmp: Path, name: str, entries: list[dict], env: str = DRIVE, policy: str = DRIVE, steps: int = 70):
    """A scripted play; returns its record and traces."""
    setup = Setup(env, {}, policy, commands, 0, steps, script(tmp, name, entries))
    rec, _, traces_path = play_script(setup, tmp / f"{name}.json")
    return rec, dict(np.load(traces_path)), traces_path


def test_commands_file_holds_the_located_edits(drive):
    store, commands_path = drive
    commands = load_commands(commands_path)
    for name, key in (("turn_left", "left"), ("turn_right", "right")):
        result = store.group(f"edit/{name}").attrs["result"]
        command = commands.commands[name]
        assert command.key == key and command.hold == result["duration"]
        assert [(e.neuron, e.value) for e in command.edits] == [(result["neuron"], result["value"])]
    assert commands.env == DRIVE and commands.store == str(Path(store.path).resolve())


@pytest.mark.parametrize("name, sign", [("turn_left", +1), ("turn_right", -1)])
def test_scripted_command_turns_the_car_the_commanded_way(drive, tmp_path, name, sign):
    store, commands = drive
    rec, on, _ = play(commands, tmp_path, "on", [{"command": name, "start": 50, "end": 60}])
    _, off, _ = play(commands, tmp_path, "off", [])
    yaw = list(on["attribute_names"]).index("yaw_rate")
    # the uncommanded play is the store's recorded episode 0, bit for bit
    assert np.array_equal(off["attributes"][:60], store.group("rollout")["attributes"][0])
    # nothing differs before the command; during it the yaw rate goes the commanded way
    assert np.array_equal(on["attributes"][:50], off["attributes"][:50])
    change = on["attributes"][50:60, yaw].mean() - off["attributes"][50:60, yaw].mean()
    assert sign * change > 0.05, f"{name}: yaw rate changed by {change:+.3f} rad/s"
    # the traces say which command and edit were on at each step
    index = list(on["command_names"]).index(name)
    assert np.array_equal(on["command"], np.where((np.arange(70) >= 50) & (np.arange(70) < 60), index, -1))
    assert np.all(on["edits"][50:60].sum(axis=1) != 0) and np.all(on["edits"][60:] == 0)
    assert rec["human_involvement"] == 1 and rec["commands_given"][0]["step"] == 50


def untimed(rec: dict) -> dict:
    """A record without what differs between identical plays: times, and the script and traces file names."""
    given = [{k: v for k, v in c.items() if k not in ("wall_time", "elapsed_s")} for c in rec["commands_given"]]
    return {k: v for k, v in rec.items() if k not in (*TIMES, "script", "traces")} | {"commands_given": given}


def test_identical_inputs_give_identical_records(drive, tmp_path):
    _, commands = drive
    entries = [{"command": "turn_left", "start": 10, "end": 20}, {"command": "turn_right", "start": 25}]
    a, _, a_path = play(commands, tmp_path, "a", entries, steps=40)
    b, _, b_path = play(commands, tmp_path, "b", entries, steps=40)
    assert a_path.read_bytes() == b_path.read_bytes()  # the traces, bit for bit
    assert untimed(a) == untimed(b)
    assert [(c["command"], c["step"], c["hold"]) for c in a["commands_given"]] == [("turn_left", 10, 10), ("turn_right", 25, 10)]


def test_keyboard_commands_apply_at_the_steps_the_keys_arrive(drive, tmp_path):
    import pygame

    _, commands = drive
    setup = Setup(DRIVE, {}, DRIVE, commands, 0, 100)
    player = LivePlayer(setup, fps=0, record_path=tmp_path / "live.json")
    keys = {5: pygame.K_LEFT, 20: pygame.K_RIGHT, 23: pygame.K_LEFT, 30: pygame.K_x, 40: pygame.K_r, 45: pygame.K_q}
    overlay = {}
    for t in range(60):
        if t in keys:
            pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=keys[t], mod=0, unicode="", scancode=0))
        if not player.tick():
            break
        overlay[t] = player.overlay()[0]
    rec = player.close()
    traces = dict(np.load(tmp_path / "live.npz"))
    left, right = (list(traces["command_names"]).index(n) for n in ("turn_left", "turn_right"))
    expected = np.full(45, -1)
    expected[5:15], expected[20:23], expected[23:33] = left, right, left  # a press replaces the command on
    assert np.array_equal(traces["command"], expected)
    assert np.array_equal(traces["episode"], np.repeat([0, 1], [40, 5])) and traces["step"][40] == 0
    value = {n: c.edits[0].value for n, c in load_commands(commands).commands.items()}
    assert np.allclose(traces["edits"][5:15].sum(axis=1), value["turn_left"]) and np.all(traces["edits"][15:20] == 0)
    assert [(c["command"], c["key"], c["step"]) for c in rec["commands_given"]] == [
        ("turn_left", "left", 5), ("turn_right", "right", 20), ("turn_left", "left", 23),
    ]  # fmt: skip
    assert rec["human_involvement"] == 3 and [e["ended"] for e in rec["episodes"]] == ["reset", "quit"]
    assert "command: turn_left (9 steps left)" in overlay[5] and "command: none" in overlay[16]
    assert json.loads((tmp_path / "live.json").read_text())["mode"] == "live"


def test_scripted_play_on_walker(walker_npz, tmp_path):
    commands = tmp_path / "walker.yaml"
    commands.write_text(
        "env: gym:Walker2d-v5\ncommands:\n"
        "  lean:\n    key: l\n    hold: 10\n    edits:\n      - {neuron: '0:3', value: 3.0}\n      - {neuron: '1:7', value: -2.0}\n"
    )
    lean = [{"command": "lean", "start": 20}]  # on for its hold: steps 20-29
    proc = cli(
        "play", "--policy", walker_npz, "--commands", commands, "--script", script(tmp_path, "on", lean),
        "--steps", 40, "--record", tmp_path / "on.json", check=True,
    )  # fmt: skip
    assert "40 steps in 1 episode(s), 1 commands given" in proc.stdout  # --env comes from the commands file
    on_path = tmp_path / "on.npz"
    on_rec, on = json.loads((tmp_path / "on.json").read_text()), dict(np.load(on_path))
    _, _, again_path = play(commands, tmp_path, "again", lean, "gym:Walker2d-v5", str(walker_npz), 40)
    _, off, _ = play(commands, tmp_path, "off", [], "gym:Walker2d-v5", str(walker_npz), 40)
    assert on_path.read_bytes() == again_path.read_bytes()
    assert np.array_equal(on["actions"][:20], off["actions"][:20])
    assert not np.array_equal(on["actions"][20], off["actions"][20])  # the edit acts at the step it starts
    assert np.array_equal(on["command"] == 0, (np.arange(40) >= 20) & (np.arange(40) < 30))
    assert np.array_equal(on["edits"][25], np.float32([3.0, -2.0])) and list(on["edit_neurons"]) == ["0:3", "1:7"]
    assert on_rec["human_involvement"] == 1 and on_rec["episodes"][0]["steps"] == 40


COMMANDS = "commands:\n  a: {key: left, edits: [{neuron: '0:1', value: 1}]}\n  b: {key: %s, edits: [{neuron: '0:2', value: -1}], hold: 5}\n"


@pytest.mark.parametrize(
    "commands, entries, message",
    [
        (COMMANDS % "left", None, "commands a and b both use key 'left'"),
        (COMMANDS % "nokey", None, "unknown key 'nokey'"),
        (COMMANDS % "q", None, "key 'q' is reserved"),
        ((COMMANDS % "up").replace("'0:2'", "'0-2'"), None, "commands.b.edits.0.neuron: neuron '0-2' is not of the form L:i"),
        ("commands: {}\n", None, "commands: Dictionary should have at least 1 item"),
        (COMMANDS % "up", [{"command": "a", "start": 10}, {"command": "b", "start": 15}], "b at step 15 starts before a (steps 10-19) ends"),
        (COMMANDS % "up", [{"command": "a", "start": 80}], "entry 1 starts at step 80 but the play has 70 steps"),
        (COMMANDS % "up", [{"command": "a", "start": 10, "end": 10}], "entry 1: end 10 is not after start 10"),
        (COMMANDS % "up", [{"command": "a", "begin": 10}], "entry 1: start: Field required"),
    ],
)
def test_bad_commands_and_scripts_are_one_line_errors(tmp_path, commands, entries, message):
    from xneuron_cli.errors import XNeuronError
    from xneuron_cli.commands.play import load_script

    (tmp_path / "c.yaml").write_text(commands)
    with pytest.raises(XNeuronError) as err:
        loaded = load_commands(tmp_path / "c.yaml")
        load_script(script(tmp_path, "s", entries), loaded, 70)
    assert message in str(err.value) and "\n" not in str(err.value)
