"""The precise-edits table: every pair fills, within its bound, from a real (small) run; the bar is applied as stated."""

from pathlib import Path

import pytest
import yaml

from xneuron_cli.experiments.precision import markdown, meets_bar, run, summarise

TARGETS = Path(__file__).resolve().parents[1] / "examples" / "targets"


def test_a_small_precision_file_fills_every_row(tmp_path):
    spec = {
        "episodes": 2, "steps": 60, "seed": 0, "repeats": 2,
        "cases": [
            {"policy": "metadrive-like", "env": "metadrive-like", "start": 20, "targets": [str(TARGETS / "turn_left.yaml")]},
            {"policy": "metadrive-like", "env": "metadrive-like", "start": 20, "duration": "end", "targets": [str(TARGETS / "cruise_faster.yaml")]},
            {"policy": "x.npz", "env": "gym:Ant-v4", "requires": str(tmp_path / "absent.npz"), "targets": [str(TARGETS / "stop.yaml")]},
        ],
    }  # fmt: skip
    path = tmp_path / "precision.yaml"
    path.write_text(yaml.safe_dump(spec))
    result = run(path, tmp_path / "out")
    rows = result["rows"]
    assert [(r["target"], r["duration"], r["sustained"]) for r in rows] == [("turn_left", 10, False), ("cruise_faster", 40, True)]
    assert all(abs(r["value"]) <= r["bound"] and r["status"] in ("reached", "not_reached") for r in rows)
    assert all(r["heldout_episodes"] == 4 and r["heldout_share"] is not None for r in rows)
    assert result["skipped"] == ["x.npz"] and result["summary"]["pairs"] == 2
    text = markdown(result, "python -m xneuron_cli.cli.precise_edits precision.yaml")
    assert "| `metadrive-like` | `metadrive-like` | turn_left | 20-29 |" in text and "## The estimate of e*" in text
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
