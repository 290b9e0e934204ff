"""Pictures: radar charts, heat map, edit traces, mp4 videos and the HTML report, checked as a person would.

A small metadrive-like store is built once; the report is opened in headless Chromium (Debian's
``chromium``), which must log nothing to the console and show a non-blank page.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest
from cdp import Browser
from helpers import TARGETS, cli
from PIL import Image

from xneuron_cli.config import EditConfig, InterveneConfig, RolloutConfig, load_target
from xneuron_cli.method.edit import edit
from xneuron_cli.method.interpret import interpret
from xneuron_cli.method.intervene import intervene
from xneuron_cli.method.locate import locate
from xneuron_cli.outputs.plots import edit_plot, interpret_plots, radar
from xneuron_cli.outputs.report import write_report
from xneuron_cli.method.rollout import rollout
from xneuron_cli.store import Store
from xneuron_cli.outputs.video import edit_frames, rollout_video
from xneuron_cli.sim.pair import open_from_store

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ROLLOUT_ARRAYS = ("observations", "actions", "activations", "attributes", "rewards", "length", "episode_seeds")


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Store:
    store = Store(tmp_path_factory.mktemp("viz") / "run")
    rollout(store, RolloutConfig(env="metadrive-like", episodes=2, steps=50, seed=0), "metadrive-like")
    intervene(store, InterveneConfig(window=1, repeats=2))
    interpret(store)
    target = load_target(TARGETS / "turn_left.yaml")
    locate(store, target)
    edit(store, target, EditConfig(start=12, duration=6, max_iterations=3))
    return store


def assert_picture(path: Path, min_size: tuple[int, int]) -> np.ndarray:
    """The PNG exists, is at least ``min_size`` pixels and is not one flat colour."""
    image = np.asarray(Image.open(path).convert("RGB"), np.float64)
    assert image.shape[1] >= min_size[0] and image.shape[0] >= min_size[1], image.shape
    assert image.std() > 10.0, f"{path} is (nearly) blank"
    return image


def test_interpret_plots_write_radars_of_the_top_neurons_and_a_heat_map(drive, tmp_path):
    paths = interpret_plots(drive, tmp_path / "plots", top=3)
    names = [p.name for p in paths]
    assert len(paths) == 4 and names[-1] == "heatmap.png" and names[0].startswith("radar_01_")
    for p in paths[:3]:
        assert_picture(p, (600, 550))
    assert_picture(paths[-1], (500, 500))


def test_radar_labels_of_17_attributes_stay_inside_and_apart():
    attrs = [f"attribute_{k}" for k in range(9)] + [f"qpos.joint_{k}" for k in range(8)]
    pref = np.linspace(-1, 1, 17) / np.abs(np.linspace(-1, 1, 17)).sum()
    fig = radar(pref, attrs, "17 attributes")
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    boxes = [label.get_window_extent(renderer) for label in fig.axes[0].get_xticklabels()]
    inside = fig.bbox
    for b in boxes:
        assert b.x0 >= inside.x0 and b.x1 <= inside.x1 and b.y0 >= inside.y0 and b.y1 <= inside.y1
    overlaps = [(i, j) for i in range(17) for j in range(i + 1, 17) if boxes[i].overlaps(boxes[j])]
    assert not overlaps, f"labels overlap: {overlaps}"


def test_edit_keeps_context_that_agrees_with_its_window(drive):
    group = drive.group("edit/turn_left")
    before = group.attrs["result"]["context"]["before"]
    edited, baseline = group["context_edited"][:], group["context_baseline"][:]
    d = group["trace_edited"].shape[1]
    assert before == 12 and edited.shape[1] == before + d + group.attrs["result"]["context"]["after"]
    # the window is the very edit evaluated, bit for bit; before it both are the recording
    assert np.array_equal(edited[:, before : before + d], group["trace_edited"][:])
    assert np.array_equal(baseline[:, before : before + d], group["trace_baseline"][:])
    assert np.array_equal(edited[:, :before], baseline[:, :before])


def test_edit_plot_of_the_stored_edit(drive, tmp_path):
    assert_picture(edit_plot(drive, "edit/turn_left", tmp_path / "edit.png"), (1000, 500))


def test_rollout_video_leaves_the_recorded_arrays_bit_identical(drive, tmp_path):
    plain, filmed = Store(tmp_path / "plain"), tmp_path / "filmed"
    rollout(plain, RolloutConfig(env="metadrive-like", episodes=1, steps=20, seed=4), "metadrive-like")
    video = tmp_path / "rollout.mp4"
    cli("rollout", "--env", "metadrive-like", "--policy", "metadrive-like", "--episodes", 1, "--steps", 20, "--seed", 4,
        "--store", filmed, "--video", video, check=True)  # fmt: skip
    a, b = plain.group("rollout"), Store(filmed).group("rollout")
    for name in ROLLOUT_ARRAYS:
        assert a[name][:].tobytes() == b[name][:].tobytes(), name
    frames = imageio.mimread(video)
    assert len(frames) == 21 and frames[0].shape == (200, 800, 3)
    assert np.asarray(frames[10], np.float64).std() > 5.0


def test_edit_video_replays_the_stored_edit_exactly(drive, tmp_path):
    env, policy = open_from_store(drive, render=True)
    try:
        frames, attrs = edit_frames(drive, "edit/turn_left", env, policy)
    finally:
        env.close()
    group = drive.group("edit/turn_left")
    context = group.attrs["result"]["context"]
    assert len(frames) == context["before"] + 6 + context["after"]
    # rendering while the edit runs changes nothing: the branch equals the stored edited trace bit for bit
    assert np.array_equal(attrs, group["context_edited"][0, context["before"] :])
    assert frames[0].shape == (404, 800, 3)  # unedited above edited, a white line between
    on, off = frames[context["before"] + 1], frames[0]
    assert (on[204:230, :60] == [200, 30, 30]).all(axis=-1).any(), "the active edit is captioned in red"
    assert not (off[204:230, :60] == [200, 30, 30]).all(axis=-1).any()


@pytest.mark.slow
def test_edit_cli_video_and_plot_leave_the_edit_bit_identical_and_json_unchanged(drive, tmp_path):
    plain = Store(shutil.copytree(drive.path, tmp_path / "plain"))
    filmed = Store(shutil.copytree(drive.path, tmp_path / "filmed"))
    edit(plain, None, EditConfig(neuron="0:3", value=2.0, start=12, duration=6))
    video, png = tmp_path / "edit.mp4", tmp_path / "edit.png"
    proc = cli("edit", "--store", filmed.path, "--neuron", "0:3", "--value", 2.0, "--start", 12, "--duration", 6,
               "--json", "--plot", png, "--video", video, check=True)  # fmt: skip
    printed = json.loads(proc.stdout)
    assert printed["status"] == "applied" and printed["edits"] == {"0:3": 2.0}
    a, b = plain.group("edit/manual-0-3"), filmed.group("edit/manual-0-3")
    assert printed == b.attrs["result"]  # --json is the record as the store keeps it, every field
    for name in ("trace_edited", "trace_baseline", "context_edited", "context_baseline"):
        assert a[name][:].tobytes() == b[name][:].tobytes(), name
    assert a.attrs["result"] == b.attrs["result"]
    context = a.attrs["result"]["context"]
    assert len(imageio.mimread(video)) == context["before"] + 6 + context["after"]
    assert_picture(png, (1000, 500))


def test_mujoco_video_renders_off_screen(tmp_path, walker_npz):
    store = Store(tmp_path / "walker")
    rollout(store, RolloutConfig(env="gym:Walker2d-v5", episodes=1, steps=8, seed=0), str(walker_npz))
    frames = imageio.mimread(rollout_video(store, tmp_path / "walker.mp4"))
    assert len(frames) == 9 and frames[0].shape == (480, 480, 3)
    assert np.asarray(frames[4], np.float64).std() > 10.0


def chromium() -> str:
    if not Path(CHROMIUM).exists():
        reason = "chromium is absent (apt-get install chromium; .ci/run installs it)"
        if os.environ.get("XNEURON_REQUIRE_CHROMIUM") == "1":
            pytest.fail(reason + " and XNEURON_REQUIRE_CHROMIUM=1")
        pytest.skip(reason)
    return CHROMIUM


@pytest.fixture(scope="module")
def report(drive, tmp_path_factory) -> Path:
    return write_report(drive, tmp_path_factory.mktemp("report") / "report.html", top=4)


def test_report_is_self_contained_with_one_row_per_neuron(drive, report):
    text = report.read_text()
    assert not re.search(r"(src|href)=\"(https?:)?//", text), "the report must load nothing from the network"
    assert text.count("data:image/png;base64,") == 4 + 1 + 1 + 1  # radars, heat map, X-neuron radar, edit plot
    n = len(drive.group("rollout").attrs["neuron_names"])
    assert len(re.findall(r"<tr data-rank=", text)) == n


COLUMN = "Array.from(document.querySelectorAll('#neurons tbody tr')).map(r => parseFloat(r.dataset.{}))"


def test_report_in_chromium_sorts_on_click_shows_pictures_and_logs_nothing(drive, report, tmp_path):
    with Browser(chromium(), tmp_path / "profile") as page:
        page.open(report.as_uri())
        assert page.js("document.images.length") == 7
        assert page.js("Array.from(document.images).filter(i => !i.naturalWidth).length") == 0, "a figure did not decode"
        impacts = page.js(COLUMN.format("impact"))
        assert len(impacts) == len(drive.group("rollout").attrs["neuron_names"]) and impacts == sorted(impacts, reverse=True)
        page.js("document.querySelector('th[data-key=preference_factor]').click()")
        factors = page.js(COLUMN.format("preferenceFactor"))
        assert factors == sorted(factors, reverse=True)
        page.js("document.querySelector('th[data-key=preference_factor]').click()")  # again: reversed
        assert page.js(COLUMN.format("preferenceFactor")) == sorted(factors)
        page.js("document.querySelector('th[data-key=impact]').click()")
        assert page.js(COLUMN.format("impact")) == sorted(impacts, reverse=True)
        shot = page.screenshot(Path(os.environ.get("XNEURON_SHOT_DIR", tmp_path)) / "report.png")
        assert not page.problems, page.problems
    image = assert_picture(shot, (1280, 1000))
    drawn = (np.abs(image - image[5, 5]).max(axis=2) > 40).mean()  # pixels unlike the page background
    coloured = (image.std(axis=2) > 30).mean()  # the charts' blue and red, not the black text
    assert drawn > 0.02 and coloured > 0.003, f"the page is nearly empty: {drawn:.3f} drawn, {coloured:.4f} coloured"


def test_report_sorts_on_load_from_the_address(report, tmp_path):
    with Browser(chromium(), tmp_path / "profile") as page:
        page.open(report.as_uri() + "#sort=impact")
        impacts = page.js(COLUMN.format("impact"))
        assert impacts == sorted(impacts) and impacts != sorted(impacts, reverse=True)
        assert not page.problems, page.problems


def test_the_browser_check_sees_console_errors(tmp_path):
    bad = tmp_path / "bad.html"
    bad.write_text("<html><body><script>console.error('boom'); missing();</script></body></html>")
    with Browser(chromium(), tmp_path / "profile") as page:
        page.open(bad.as_uri())
        problems = page.problems
    assert any("boom" in p for p in problems) and any("missing" in p for p in problems), problems


def test_report_cli_writes_the_file_and_refuses_a_missing_store(drive, tmp_path):
    out = tmp_path / "sub" / "r.html"
    proc = cli("report", "--store", drive.path, "--out", out, "--top", 1, check=True)
    assert out.exists() and out.read_text().count("<tr data-rank=") == len(drive.group("rollout").attrs["neuron_names"])
    assert "wrote" in proc.stdout
    proc = cli("report", "--store", tmp_path / "nothing", "--out", tmp_path / "x.html")
    assert proc.returncode == 1 and proc.stderr.startswith("error: no store at") and "Traceback" not in proc.stderr


@pytest.fixture(scope="module")
def two_edits(drive, tmp_path_factory) -> Path:
    """The drive store with a second edit that cannot be reached (a yaw rate no neuron gives within its bound) and
    Policy Dissection run on it: the report must tell the two edits apart."""
    import shutil

    from xneuron_cli.baselines.dissect import dissect
    from xneuron_cli.config import Target

    store = Store(shutil.copytree(drive.path, tmp_path_factory.mktemp("two") / "run"))
    impossible = Target(name="spin_left", delta={"yaw_rate": 5.0})
    locate(store, impossible)
    result = edit(store, impossible, EditConfig(start=12, duration=6, max_iterations=2, candidates=1))
    assert result.status == "not_reached"
    dissect(store)
    return write_report(store, store.path.parent / "report.html", top=1)


def test_the_report_says_which_edit_worked_and_what_else_moved(two_edits, tmp_path):
    """Read as a person reads it, in Chromium: each edit's status, its share and held-out share, and every attribute's
    change, the unasked ones and the steps after the edit included; Policy Dissection's ranking and how each step
    was made."""
    with Browser(chromium(), tmp_path / "profile") as page:
        page.open(two_edits.as_uri())
        statuses = page.js("Array.from(document.querySelectorAll('h3.edit')).map(h => [h.dataset.status, h.textContent])")
        assert sorted(s for s, _ in statuses) == ["not_reached", "reached"], statuses
        assert {t for _, t in statuses} == {"turn_left: reached", "spin_left: not reached"}
        facts = page.js("Array.from(document.querySelectorAll('h3.edit + p + dl')).map(d => d.innerText)")
        assert all("share (held-out episodes)" in f and "ended during the edit" in f and "|e| <=" in f for f in facts), facts
        tables = page.js("Array.from(document.querySelectorAll('table.changes')).map(t => t.innerText)")
        assert len(tables) == 2 and all("0 (unasked)" in t and "after the edit" in t and "lateral_offset" in t for t in tables)
        assert "projected on the asked one" in page.js("document.body.innerText")
        assert page.js("document.querySelectorAll('#dissect tbody tr').length") == 6  # one matched neuron per attribute
        steps = page.js("Array.from(document.querySelectorAll('#provenance tbody tr td:first-child')).map(c => c.textContent)")
        assert {"rollout", "edit/turn_left", "edit/spin_left", "dissect"} <= set(steps)
        page.js("document.querySelector('h3.edit').scrollIntoView()")
        shot = page.screenshot(Path(os.environ.get("XNEURON_SHOT_DIR", tmp_path)) / "report-edits.png")
        assert not page.problems, page.problems
    assert_picture(shot, (1280, 1000))


def test_course_view_frames_the_course_not_the_furthest_walker():
    from xneuron_cli.outputs.plots import course_view

    # checkpoints (8, 0), (14, -8), (6, -12): the box with the start is x 0..14, y -12..0; margin max(8, 14 / 2) = 8
    low, high = course_view([(8.0, 0.0), (14.0, -8.0), (6.0, -12.0)])
    assert np.allclose(low, [-8.0, -20.0]) and np.allclose(high, [22.0, 8.0])
    low, high = course_view([(40.0, 0.0)])  # a longer course: half its side, 20 m
    assert np.allclose(low, [-20.0, -20.0]) and np.allclose(high, [60.0, 20.0])
