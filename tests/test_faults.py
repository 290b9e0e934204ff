"""The store under harder faults: half-made folders, torn metadata and chunks, and a storm of kill -9."""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
import zarr

from helpers import cli, messages, tree_digest
from xneuron_cli.config import DissectConfig, EditConfig, InterveneConfig, LocateConfig, RolloutConfig, load_target
from xneuron_cli.baselines.dissect import dissect
from xneuron_cli.method.edit import edit
from xneuron_cli.errors import XNeuronError
from xneuron_cli.method.interpret import interpret
from xneuron_cli.method.intervene import intervene
from xneuron_cli.method.locate import locate
from xneuron_cli.method.rollout import rollout
from xneuron_cli.store import Store
from xneuron_cli.sim.units import Runtime

ROOT = Path(__file__).resolve().parents[1]
TARGET = ROOT / "examples" / "targets" / "turn_left.yaml"


def pipeline(path: Path, force_from: str | None = None) -> None:
    """The small driving pipeline, every step with the same config; ``force_from`` forces that step."""
    store = Store(path)
    target = load_target(TARGET)
    steps = [
        ("rollout", lambda f: rollout(store, RolloutConfig(env="metadrive-like", episodes=2, steps=30, seed=0), "metadrive-like", Runtime(force=f))),
        ("intervene", lambda f: intervene(store, InterveneConfig(window=1, repeats=2), Runtime(force=f))),
        ("interpret", lambda f: interpret(store, Runtime(force=f))),
        ("locate", lambda f: locate(store, target, LocateConfig(top=2), Runtime(force=f))),
        ("edit", lambda f: edit(store, target, EditConfig(start=10, duration=5, episodes=2, heldout=1, max_iterations=2), Runtime(force=f))),
        ("dissect", lambda f: dissect(store, DissectConfig(window=8), Runtime(force=f))),
    ]
    for name, run in steps:
        run(name == force_from)


def arrays(path: Path) -> dict[str, bytes]:
    root = zarr.open_group(str(path), mode="r")
    out = {}

    def walk(group, prefix=""):
        for name, a in group.arrays():
            out[prefix + name] = a[...].tobytes()
        for name, g in group.groups():
            walk(g, f"{prefix}{name}/")

    walk(root)
    return out


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("faults") / "run"
    pipeline(path)
    return path


def test_a_folder_with_only_xneuron_leftovers_is_a_fresh_store(tmp_path):
    path = tmp_path / "half"
    (path / ".locks").mkdir(parents=True)
    (path / ".locks" / "rollout.lock").write_text("")
    (path / ".zarr.json.0123.xneuron-tmp").write_text("{")
    rollout(Store(path), RolloutConfig(env="metadrive-like", episodes=1, steps=8), "metadrive-like")
    assert Store(path).has("rollout") and not (path / ".locks").exists()
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(XNeuronError, match="not an xneuron store"):
        Store(foreign)


def test_locks_live_beside_the_store(finished):
    assert not (finished / ".locks").exists()
    assert (finished.parent / f".{finished.name}.locks").is_dir()
    assert not [p for p in finished.rglob("*") if p.name.endswith(".xneuron-tmp")]


def test_a_new_stores_root_is_written_once_with_its_format(tmp_path, monkeypatch):
    """A kill can fall between any two writes: the root's metadata is never on disk without the store's format
    (a kill storm once left a root written by zarr and killed before the format was added: no run opened it)."""
    from xneuron_cli.store import zarr_store

    roots, real = [], zarr_store.durable_write

    def recording(path, data):
        if Path(path) == tmp_path / "s" / "zarr.json":
            roots.append(json.loads(bytes(data)))
        return real(path, data)

    monkeypatch.setattr(zarr_store, "durable_write", recording)
    store = Store(tmp_path / "s")
    store.root.create_group("rollout")
    assert roots and all(r["attributes"].get("xneuron_format") == zarr_store.FORMAT_VERSION for r in roots)
    assert Store(tmp_path / "s", create=False).root.attrs["xneuron_format"] == zarr_store.FORMAT_VERSION


def test_a_torn_root_metadata_file_is_rewritten_and_every_step_kept(finished, tmp_path):
    path = shutil.copytree(finished, tmp_path / "run")
    before = {k: v for k, v in tree_digest(path).items() if k != "zarr.json"}
    with open(path / "zarr.json", "r+b") as f:
        f.truncate(20)
    store = Store(path)
    assert any("repaired" in n for n in store.notes) and store.has("edit/turn_left")
    assert {k: v for k, v in tree_digest(path).items() if k != "zarr.json"} == before
    pipeline(path)  # every step a cache hit
    assert arrays(path) == arrays(finished)


def test_a_step_killed_after_completing_but_before_consolidating_is_consolidated_by_its_cache_hit(finished, tmp_path):
    """A kill between marking a step complete and rewriting the root's consolidated metadata leaves a reader that
    uses it (zarr's default, xarray) blind to the step; the next run finds the step cached and consolidates."""
    path = shutil.copytree(finished, tmp_path / "run")
    root = json.loads((path / "zarr.json").read_text())
    members = root["consolidated_metadata"]["metadata"]
    root["consolidated_metadata"]["metadata"] = {k: v for k, v in members.items() if k.split("/")[0] != "interpret"}
    (path / "zarr.json").write_text(json.dumps(root))  # the root as consolidated before interpret completed
    later = (path / "zarr.json").stat().st_mtime + 1
    os.utime(path / "interpret" / "zarr.json", (later, later))  # interpret marked complete after it
    assert not any(k.startswith("interpret") for k in arrays(path))  # what the kill leaves a reader
    pipeline(path)  # every step a cache hit
    assert arrays(path) == arrays(finished)


def _write(store: Store, step: str, values: list[float], force: bool = False) -> None:
    group, _ = store.begin(step, {"values": values}, force)
    store.array(group, "v", (len(values),), (len(values),), "float64", float("nan"))[...] = values
    store.complete(step)


def test_a_deferring_store_consolidates_on_its_last_call_and_forgets_what_it_read_on_a_rewrite(tmp_path):
    """evaluate's results store refreshes the consolidated metadata every few seconds, not after every one of its
    hundreds of steps: a step completed in between is seen by consolidated readers once the writer's last call
    (or, after a kill, the step's next cache hit) refreshes it. ``Store.read`` keeps small arrays of complete
    steps in memory, and a rewrite through the same Store is read anew."""
    path = tmp_path / "results"
    store = Store(path, consolidate_every=3600)
    _write(store, "locating/a", [1.0, 2.0, 3.0])  # the first refresh is not deferred
    _write(store, "locating/b", [4.0])
    assert set(arrays(path)) == {"locating/a/v"}  # b is on disk, not yet in the consolidated metadata
    assert zarr.open_group(str(path), mode="r", use_consolidated=False)["locating/b/v"][0] == 4.0
    store.consolidate_pending()
    assert set(arrays(path)) == {"locating/a/v", "locating/b/v"}

    first = store.read("locating/a", "v")
    assert first.tolist() == [1.0, 2.0, 3.0] and store.read("locating/a", "v") is first
    with pytest.raises(ValueError):
        first[0] = 9.0  # read-only: every reader shares it
    _write(store, "locating/a", [7.0, 8.0], force=True)  # a replaced step is refreshed at once: its shape changed
    assert arrays(path)["locating/a/v"] == np.array([7.0, 8.0]).tobytes()
    assert store.read("locating/a", "v").tolist() == [7.0, 8.0]
    assert Store(path).read("locating/a", "v").tolist() == [7.0, 8.0]

    _write(store, "locating/c", [5.0])  # deferred, then the writer is killed before its last call
    later = (path / "zarr.json").stat().st_mtime + 1
    os.utime(path / "locating" / "c" / "zarr.json", (later, later))
    assert "locating/c/v" not in arrays(path)
    assert Store(path).begin("locating/c", {"values": [5.0]})[1] == "cached"
    assert "locating/c/v" in arrays(path)


def _files(path: Path) -> tuple[list[Path], list[Path]]:
    metadata = sorted(p for p in path.rglob("zarr.json") if p.parent != path)
    chunks = sorted(p for p in path.rglob("*") if p.is_file() and "/c/" in p.as_posix())
    return metadata, chunks


@pytest.mark.slow
def test_every_torn_metadata_file_and_a_sample_of_torn_chunks_is_a_one_line_error_or_a_repair(finished, tmp_path):
    """Each file cut at a random byte, one at a time: the pipeline rerun either repairs it transparently or
    stops with a one-line error naming the damaged step, which --force on that step then recomputes. Either
    way the final arrays are the original's bit for bit (nothing damaged was read as data), and the steps
    before the damaged one are never touched."""
    want = arrays(finished)
    metadata, chunks = _files(finished)
    rng = random.Random(0)
    sample = metadata + rng.sample(chunks, min(12, len(chunks)))
    outcomes = {"repaired": 0, "error": 0}
    for original in sample:
        path = tmp_path / "case"
        shutil.rmtree(path, ignore_errors=True)
        shutil.copytree(finished, path)
        victim = path / original.relative_to(finished)
        size = victim.stat().st_size
        with open(victim, "r+b") as f:
            f.truncate(rng.randrange(0, max(size - 1, 1)))
        step = victim.relative_to(path).parts[0]
        others = {k: v for k, v in tree_digest(path).items() if not k.startswith(step)}
        try:
            pipeline(path)
            outcomes["repaired"] += 1
        except XNeuronError as exc:  # anything else would be a traceback
            message = str(exc)
            assert "\n" not in message and "damaged" in message and "force=True" in message, (victim, message)
            named = message.split(" in ")[0]
            assert named.split("/")[0] == step, (victim, message)
            outcomes["error"] += 1
            pipeline(path, force_from=step)
        got = arrays(path)
        assert got.keys() == want.keys() and all(got[k] == want[k] for k in want), victim
        kept = {k: v for k, v in tree_digest(path).items() if k in others}
        before_step = {k for k in others if k.split("/")[0] in _before(step)}
        assert all(kept[k] == others[k] for k in before_step), victim
    assert outcomes["repaired"] > 0 and outcomes["error"] > 0, outcomes


def _before(step: str) -> list[str]:
    order = ["rollout", "intervene", "interpret", "locate", "edit"]
    return order[: order.index(step)] if step in order else ["rollout"]


def test_a_flipped_byte_in_a_chunk_is_never_read_as_data(finished, tmp_path):
    path = shutil.copytree(finished, tmp_path / "flip")
    chunk = next(p for p in sorted((path / "intervene" / "delta" / "c").rglob("*")) if p.is_file())
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x40
    chunk.write_bytes(bytes(data))
    proc = cli("interpret", "--store", path, "--force")
    assert proc.returncode == 1 and "damaged" in proc.stderr and "xneuron intervene" in proc.stderr and "Traceback" not in proc.stderr
    assert len(messages(proc.stderr)) == 1
    again = cli("intervene", "--store", path, "--window", "1", "--repeats", "2", check=True)
    assert "recomputing 1 unit(s) of intervene" in again.stdout + again.stderr
    cli("interpret", "--store", path, check=True)
    assert arrays(path)["intervene/delta"] == arrays(finished)["intervene/delta"]


SUITE = {
    "name": "storm", "env": "metadrive-like", "policy": "metadrive-like", "rollout": {"episodes": 2, "steps": 60, "seeds": [0]},
    "repeats": 1, "behaviours": [str(TARGET)], "top": 2,
    "methods": [{"name": "X-neuron w=1", "window": 1}, {"name": "Policy Dissection", "kind": "dissect"}],
    "edit": {"start": 30, "duration": 8, "episodes": 2, "max_iterations": 3, "heldout": 1},
}  # fmt: skip


def _newest(path: Path) -> float:
    """The latest modification time of any file under ``path`` (0 if there is none yet)."""
    times = [p.stat().st_mtime for p in path.rglob("*") if p.is_file()] if path.exists() else []
    return max(times, default=0.0)


def _storm(args: list, kills: int, rng: random.Random, watch: Path) -> int:
    """Start the command, wait until it has written into ``watch`` (it is mid-step, whatever the machine's
    speed), kill -9 it up to half a second later; ``kills`` times, then let it finish. Kills that hit."""
    hit = 0
    for _ in range(kills):
        started = time.time()
        proc = subprocess.Popen([sys.executable, "-m", "xneuron_cli.cli", *map(str, args)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 300
        while proc.poll() is None and _newest(watch) < started and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(rng.uniform(0.0, 0.5))
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            hit += 1
        _, stderr = proc.communicate()
        assert b"Traceback" not in stderr, stderr.decode()
    cli(*args, check=True)
    return hit


@pytest.mark.slow
def test_a_kill_storm_ends_with_the_uninterrupted_arrays_and_tables(tmp_path):
    rng = random.Random(7)
    suite = tmp_path / "storm.yaml"
    suite.write_text(yaml.safe_dump(SUITE))
    roll = ["--env", "metadrive-like", "--policy", "metadrive-like", "--episodes", "6", "--steps", "60", "--workers", "1"]
    calm, stormy = tmp_path / "calm", tmp_path / "stormy"
    cli("rollout", *roll, "--store", calm, check=True)
    cli("intervene", "--store", calm, "--repeats", "2", "--workers", "1", check=True)
    cli("evaluate", suite, "--out-dir", tmp_path / "calm-eval", check=True)
    hits = _storm(["rollout", *roll, "--store", stormy], 5, rng, stormy)
    hits += _storm(["intervene", "--store", stormy, "--repeats", "2", "--workers", "1"], 5, rng, stormy)
    hits += _storm(["evaluate", suite, "--out-dir", tmp_path / "stormy-eval"], 4, rng, tmp_path / "stormy-eval")
    assert hits >= 10, hits  # most kills land mid-step (a kill after the command ended is no test)
    for step in ("rollout", "intervene"):
        a, b = arrays(calm), arrays(stormy)
        assert {k: v for k, v in b.items() if k.startswith(step)} == {k: v for k, v in a.items() if k.startswith(step)}
    text = lambda name: (tmp_path / name / "storm" / "results.md").read_text()  # noqa: E731
    assert text("stormy-eval") == text("calm-eval")
    assert _attrs(tmp_path / "stormy-eval" / "storm" / "results") == _attrs(tmp_path / "calm-eval" / "storm" / "results")


def _attrs(path: Path) -> dict:
    root = zarr.open_group(str(path), mode="r")
    out = {}

    def walk(group, prefix=""):
        for name, g in group.groups():
            attrs = dict(g.attrs)
            if "result" in attrs or "rows" in attrs:
                out[prefix + name] = {k: v for k, v in attrs.items() if k not in ("started", "finished", "command")}
            walk(g, f"{prefix}{name}/")

    walk(root)
    return out


def test_a_kill_between_two_coordinate_arrays_is_mended_by_the_resumed_step(finished, tmp_path):
    """The kill storm once landed after rollout wrote its ``attribute`` coordinates and before ``unit``: the resumed
    rollout must write the missing one (and rewrite one left empty), not skip both."""
    path = shutil.copytree(finished, tmp_path / "run")
    root = zarr.open_group(str(path), mode="r+", use_consolidated=False)
    units = root["rollout/unit"][...]
    del root["rollout/unit"]
    root["rollout"].attrs["complete"] = False
    root["rollout/done"][0] = False
    root["rollout/layer"][...] = 0  # and one written empty: as a kill between creating it and filling it leaves it
    store = Store(path)
    rollout(store, RolloutConfig(env="metadrive-like", episodes=2, steps=30, seed=0), "metadrive-like")
    group = Store(path).group("rollout")
    assert np.array_equal(group["unit"][...], units) and group["layer"][...].max() == 1
