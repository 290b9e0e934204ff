"""Bad input through the real CLI: a one-line error, a non-zero exit, no traceback, and nothing stored lost."""

from __future__ import annotations

import pytest

from helpers import cli, messages, tree_digest

WALKER = "gym:Walker2d-v5"


@pytest.fixture(scope="module")
def store(tmp_path_factory, walker_npz):
    path = tmp_path_factory.mktemp("bad") / "run"
    from xneuron_cli.config import InterveneConfig, RolloutConfig
    from xneuron_cli.method.interpret import interpret
    from xneuron_cli.method.intervene import intervene
    from xneuron_cli.method.rollout import rollout
    from xneuron_cli.store import Store

    run = Store(path)  # made through the library: what is tested is the CLI's answer to bad input on it
    rollout(run, RolloutConfig(env=WALKER, episodes=1, steps=20), str(walker_npz))
    intervene(run, InterveneConfig(window=1, repeats=1))
    interpret(run)
    return path


def cases(store, walker_npz, tmp):
    good = ["--policy", str(walker_npz), "--episodes", "1", "--steps", "20"]
    (tmp / "bad.yaml").write_text("name: x\ndelta: {vel_x: 1\n")
    (tmp / "unknown.yaml").write_text("name: x\ndelta: {speed_of_light: 1}\n")
    (tmp / "a_file").write_text("not a store")
    (tmp / "junk.zip").write_bytes(b"PK\x03\x04 not really a zip")
    lean = "commands:\n  lean:\n    key: l\n    edits: [{neuron: '%s', value: 1.0}]\n"
    (tmp / "cmds.yaml").write_text(lean % "0:3")
    (tmp / "no_neuron.yaml").write_text(lean % "7:1")
    (tmp / "reserved.yaml").write_text((lean % "0:3").replace("key: l", "key: r"))
    (tmp / "broken.yaml").write_text("commands:\n  lean: {key: l, edits: [\n")
    (tmp / "script.yaml").write_text("- {command: jump, start: 5}\n")
    (tmp / "ok_script.yaml").write_text("- {command: lean, start: 5}\n")
    play = ["play", "--env", WALKER, "--policy", str(walker_npz), "--steps", "10", "--record", tmp / "rec.json"]
    return [
        (["rollout", "--env", "gym:NoSuchEnv-v0", *good, "--store", store], "cannot make gymnasium env 'NoSuchEnv-v0'"),
        (["rollout", "--env", "carla", *good, "--store", store], "unknown env 'carla'"),
        (["rollout", "--env", WALKER, *good, "--env-kwargs", "{density: 2", "--store", store], "--env-kwargs is not valid JSON"),
        (["rollout", "--env", WALKER, *good, "--env-kwargs", '{"no_such_kwarg": 1}', "--store", store], "bad --env-kwargs"),
        (["rollout", "--env", WALKER, "--policy", "no-such-policy", "--store", store], "neither a bundled policy"),
        (["rollout", "--env", WALKER, "--policy", tmp / "junk.zip", "--store", store], "unknown policy format"),
        (
            ["rollout", "--env", WALKER, *good, "--env-kwargs", '{"exclude_current_positions_from_observation": false}', "--store", store],
            "expects 17 observations but gym:Walker2d-v5 gives 18",
        ),
        (["rollout", "--env", "gym:Ant-v4", *good, "--store", store], "acts in 6 dimensions but the env has 8"),
        (["rollout", "--env", WALKER, *good[:2], "--episodes", "2", "--steps", "20", "--store", store], "made with another config"),
        (["rollout", "--env", WALKER, *good[:2], "--episodes", "0", "--store", tmp / "new"], "--episodes: Input should be greater than 0"),
        (["rollout", "--env", WALKER, *good, "--store", tmp / "a_file"], "is a file, not a directory"),
        (["intervene", "--store", tmp / "nothing_here"], "no store at"),
        (["intervene", "--store", store, "--repeats", "-3"], "--repeats: Input should be greater than 0"),
        (["intervene", "--store", store, "--window", "-1"], "--window: Input should be greater than or equal to 0"),
        (["intervene", "--store", store, "--window", "20"], "--window 20 is not shorter than the episodes"),
        (["intervene", "--store", store, "--window", "2", "--repeats", "1"], "another config (window: 1 stored, 2 now)"),
        (["locate", "--store", store, "--target", tmp / "bad.yaml"], "malformed YAML at line 3"),
        (["locate", "--store", store, "--target", tmp / "unknown.yaml"], "unknown attribute 'speed_of_light'"),
        (["locate", "--store", store, "--target", tmp / "missing.yaml"], "does not exist"),
        (["edit", "--store", store, "--neuron", "7:1", "--value", "1"], "does not exist; this policy has layer 0"),
        (["edit", "--store", store], "edit needs --target FILE, or both --neuron"),
        (["commands", "--store", store, "--from-edits", "turn_left", "--out", tmp / "c.yaml"], "has no finished edit 'turn_left'; make it with `xneuron edit"),
        (["commands", "--store", store, "--from-edits", "x", "--keys", "x", "--out", tmp / "c.yaml"], "--keys 'x' is not NAME=KEY"),
        ([*play, "--commands", tmp / "no_neuron.yaml", "--script", tmp / "ok_script.yaml"], "command lean: neuron '7:1' does not exist; this policy has layer 0"),
        ([*play, "--commands", tmp / "broken.yaml", "--script", tmp / "ok_script.yaml"], "broken.yaml is malformed YAML at line"),
        ([*play, "--commands", tmp / "reserved.yaml", "--script", tmp / "ok_script.yaml"], "key 'r' is reserved"),
        ([*play, "--commands", tmp / "cmds.yaml", "--script", tmp / "script.yaml"], "entry 1: unknown command 'jump'; the commands file has lean"),
    ]


@pytest.mark.slow
def test_each_bad_input_gets_one_line_and_changes_nothing(store, walker_npz, tmp_path):
    for args, message in cases(store, walker_npz, tmp_path):
        before = tree_digest(store)
        proc = cli(*args)
        where = f"xneuron {' '.join(map(str, args))}"
        assert proc.returncode == 1, f"{where}: exit {proc.returncode}\n{proc.stderr}"
        lines = messages(proc.stderr)
        assert len(lines) == 1 and lines[0].startswith("error: "), f"{where}: {proc.stderr!r}"
        assert message in lines[0], f"{where}: {lines[0]!r} lacks {message!r}"
        assert "Traceback" not in proc.stderr + proc.stdout
        assert tree_digest(store) == before, f"{where} changed the store"


def _mount(*args: str) -> bool:
    import subprocess

    return subprocess.run(["mount", *args], capture_output=True).returncode == 0


def _umount(path) -> None:
    import subprocess

    subprocess.run(["umount", str(path)], capture_output=True)


def test_read_only_store(store, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    if not (_mount("--bind", str(store), str(ro)) and _mount("-o", "remount,ro,bind", str(ro))):
        _umount(ro)
        pytest.skip("cannot make a read-only bind mount here (needs root and mount rights)")
    try:
        before = tree_digest(store)
        proc = cli("intervene", "--store", ro, "--window", "2", "--repeats", "1", "--force")
        assert proc.returncode == 1 and messages(proc.stderr) == [f"error: store {ro} is read-only; pass a writable --store (or copy it elsewhere)"]
        assert tree_digest(store) == before
    finally:
        _umount(ro)


@pytest.mark.slow
def test_full_disk_is_one_line_and_keeps_what_was_stored(walker_npz, tmp_path):
    disk = tmp_path / "disk"
    disk.mkdir()
    if not _mount("-t", "tmpfs", "-o", "size=2m", "tmpfs", str(disk)):
        pytest.skip("cannot mount a small tmpfs here (needs root and mount rights)")
    try:
        run = disk / "run"
        cli("rollout", "--env", WALKER, "--policy", walker_npz, "--episodes", "1", "--steps", "20", "--store", run, "--workers", "1", check=True)
        rollout_before = tree_digest(run / "rollout")
        import os

        free = os.statvfs(disk).f_bavail * os.statvfs(disk).f_frsize
        (disk / "ballast").write_bytes(b"\0" * max(0, free - 16 * 1024))  # leave 16 KiB: less than one delta chunk
        proc = cli("intervene", "--store", run, "--window", "1", "--repeats", "2", "--workers", "1")
        assert proc.returncode == 1, proc.stderr
        assert messages(proc.stderr)[0].startswith("error: no space left on the device holding the store")
        assert len(messages(proc.stderr)) == 1 and "Traceback" not in proc.stderr
        assert tree_digest(run / "rollout") == rollout_before
        (disk / "ballast").unlink()
        again = cli("intervene", "--store", run, "--window", "1", "--repeats", "2", "--workers", "1", check=True)
        assert "intervene: " in again.stdout
    finally:
        _umount(disk)
