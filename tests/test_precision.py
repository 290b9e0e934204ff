"""The precise-edits table: every pair fills, within its bound, from a real (small) run; the bar is applied as stated."""

from pathlib import Path

import numpy as np
import pytest
import yaml

from xneuron_cli.experiments.precision import compare_units, markdown, meets_bar, run, summarise
from xneuron_cli.store import Store

TARGETS = Path(__file__).resolve().parents[1] / "examples" / "targets"


def test_a_small_precision_file_fills_every_row(tmp_path):
    spec = {
        "episodes": 2, "steps": 60, "seed": 0, "repeats": 2,
        "cases": [
            {"policy": "metadrive-like", "env": "metadrive-like", "start": 20, "targets": [str(TARGETS / "turn_left.yaml")],
             "units": ["neurons", "features"]},
            {"policy": "metadrive-like", "env": "metadrive-like", "start": 20, "duration": "end", "targets": [str(TARGETS / "cruise_faster.yaml")],
             "candidates": 2},
            {"policy": "x.npz", "env": "gym:Ant-v4", "requires": str(tmp_path / "absent.npz"), "targets": [str(TARGETS / "stop.yaml")]},
        ],
    }  # fmt: skip
    path = tmp_path / "precision.yaml"
    path.write_text(yaml.safe_dump(spec))
    result = run(path, tmp_path / "out")
    rows = result["rows"]
    assert [(r["target"], r["duration"], r["sustained"], r["units"]) for r in rows] == [
        ("turn_left", 10, False, "neurons"), ("turn_left", 10, False, "features"), ("cruise_faster", 40, True, "neurons")]
    assert all(abs(r["value"]) <= r["bound"] and r["status"] in ("reached", "not_reached") for r in rows)
    assert all(r["heldout_episodes"] == 4 and r["heldout_share"] is not None for r in rows)
    assert [r["candidates"] for r in rows] == [3, 3, 2] and rows[2]["tried"] <= 2  # the case's own budget
    assert result["skipped"] == ["x.npz"] and result["summary"]["pairs"] == 2  # the neurons' pairs
    feature = rows[1]
    assert rows[0]["offset"] == abs(rows[0]["value"]) and feature["neuron"].startswith(("f0:", "f1:"))
    features = Store(tmp_path / "out" / "metadrive-like-T60-features", create=False)
    names = features.group("features").attrs["unit_names"]
    v = features.read("features", "directions")[names.index(feature["neuron"])].astype(np.float64)
    assert feature["offset"] == pytest.approx(abs(feature["value"]) * np.linalg.norm(v), rel=1e-9)
    assert result["units"]["pairs"] == 1
    text = markdown(result, "python -m xneuron_cli.cli.precise_edits precision.yaml")
    assert "| `metadrive-like` | `metadrive-like` | turn_left | 20-29 |" in text and "## The estimate of e*" in text
    assert f"| {feature['neuron']} |" in text and "on the 1 pairs edited both ways" in text
    assert "a rollout of 2 episodes (seed 0), intervene w = 1 with 2 moments per episode" in text  # the file's, not defaults
    assert "judged on 4 fresh held-out episodes" in text and "up to 3 candidates down the ranking (2 for `metadrive-like`)" in text
    with pytest.raises(Exception, match="absent"):
        run(path, tmp_path / "out", require_shared=True)


def test_the_bar_counts_only_reached_held_out_in_band_without_falls():
    base = {"status": "reached", "heldout_share": 1.1, "heldout_ended": 0, "fall_ok": False, "value": 2.0, "bound": 5.0,
            "estimates": {"paper": 1.0, "projected": 4.0}}  # fmt: skip
    assert meets_bar(base)
    assert not meets_bar(base | {"status": "not_reached"})
    assert not meets_bar(base | {"heldout_share": 1.3}) and not meets_bar(base | {"heldout_share": 0.7})
    assert not meets_bar(base | {"heldout_ended": 1}) and meets_bar(base | {"heldout_ended": 1, "fall_ok": True})
    s = summarise([base, base | {"status": "not_reached"}])
    assert (s["pairs"], s["reached"], s["heldout_in_band"], s["within_bound"]) == (2, 1, 1, 2)
    # |log(1/2)| = |log(4/2)| = 0.69: both estimates a factor of 2 off on the reached pair
    assert s["estimates"]["paper"]["median_abs_log_ratio"] == pytest.approx(0.693, abs=1e-3)
    assert s["estimates"]["projected"]["within_factor_2"] == 1.0


def test_feature_edits_are_compared_with_neuron_edits_on_the_pairs_edited_both_ways():
    pair = {"policy": "p", "env": "e", "start": 50, "duration": 10, "heldout_ended": 0, "fall_ok": False}
    rows = [pair | {"target": "a", "units": "neurons", "status": "reached", "heldout_share": 1.0, "offset": 4.0},
            pair | {"target": "a", "units": "features", "status": "reached", "heldout_share": 0.5, "offset": 2.0},
            pair | {"target": "b", "units": "neurons", "status": "not_reached", "heldout_share": 0.2, "offset": 9.0},
            pair | {"target": "b", "units": "features", "status": "reached", "heldout_share": 1.0, "offset": 3.0},
            pair | {"target": "c", "units": "neurons", "status": "reached", "heldout_share": 1.0, "offset": 1.0}]  # fmt: skip
    got = compare_units(rows)
    assert got == {"pairs": 2, "neurons": {"reached": 1, "heldout_in_band": 1}, "features": {"reached": 2, "heldout_in_band": 1},
                   "both_reached": 1, "median_offset_ratio": 0.5}  # fmt: skip
    assert compare_units(rows[4:]) is None
