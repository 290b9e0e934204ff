"""``evaluate``: behaviour criteria by hand, and a small real suite on metadrive-like checked against the stores."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from helpers import cli, messages, tree_digest
from xneuron_cli.config import CourseTune, RolloutConfig, SharedControl, Success, load_target
from xneuron_cli.baselines.dissect import spectra
from xneuron_cli.errors import StaleStepError, XNeuronError
from xneuron_cli.experiments.control import _search_one, _tuned_value, is_course_step
from xneuron_cli.method.rollout import rollout
from xneuron_cli.method.runner import EditRunner
from xneuron_cli.experiments.judging import passes
from xneuron_cli.experiments.locating import random_draws, random_pool, variant
from xneuron_cli.experiments.suites import evaluate, load_suite, reduced
from xneuron_cli.sim.pair import open_from_store
from xneuron_cli.store import Store
from xneuron_cli.store.records import InterveneInfo, RolloutInfo
from xneuron_cli.store.steps import Step, run_step

ROOT = Path(__file__).resolve().parents[1]
TARGETS = ROOT / "examples" / "targets"
NAMES = ["speed", "heading"]


def judge(criteria: list[dict], edited, baseline, failed=None, no_failure: bool = True) -> bool:
    success = Success(criteria=criteria, no_failure=no_failure)
    edited, baseline = np.array(edited, float), np.array(baseline, float)
    failed = np.zeros(len(edited), bool) if failed is None else np.array(failed)
    return passes(edited, baseline, failed, success, NAMES)


def test_each_criterion_against_hand_values():
    base = [[10.0, 0.0], [10.0, 0.0], [10.0, 0.0]]
    turned = [[9.5, 0.02], [9.0, 0.06], [8.5, 0.04]]  # heading change reaches 0.06 at step 1; speed falls to 85 %
    assert judge([{"attribute": "heading", "reach": 0.05}], turned, base)
    assert not judge([{"attribute": "heading", "reach": 0.07}], turned, base)
    assert not judge([{"attribute": "heading", "reach": -0.05}], turned, base)  # the sign is the direction
    assert judge([{"attribute": "heading", "mean": 0.04}], turned, base)  # mean change 0.04
    assert not judge([{"attribute": "heading", "mean": 0.041}], turned, base)
    assert judge([{"attribute": "speed", "keep_ratio": 0.85}], turned, base)
    assert not judge([{"attribute": "speed", "keep_ratio": 0.86}], turned, base)
    assert judge([{"attribute": "heading", "keep_within": 0.06}], turned, base)
    assert not judge([{"attribute": "heading", "keep_within": 0.05}], turned, base)
    assert judge([{"attribute": "speed", "mean": -1.0}], turned, base)  # slowed by 1.0 on average
    both = [{"attribute": "heading", "reach": 0.05}, {"attribute": "speed", "keep_ratio": 0.9}]
    assert not judge(both, turned, base)  # every criterion must hold


def test_a_failure_fails_unless_allowed():
    base, turned = [[10.0, 0.0]] * 2, [[10.0, 0.1]] * 2
    criteria = [{"attribute": "heading", "reach": 0.05}]
    assert not judge(criteria, turned, base, failed=[False, True])
    assert judge(criteria, turned, base, failed=[False, True], no_failure=False)


@pytest.mark.parametrize(
    "success, message",
    [
        ({"criteria": [{"attribute": "speed"}]}, "needs exactly one of reach, mean, keep_ratio, keep_within, got none"),
        ({"criteria": [{"attribute": "speed", "reach": 1, "mean": 1}]}, "got 2"),
        ({"criteria": [{"attribute": "speed", "reach": 0}]}, "must be non-zero"),
        ({"criteria": []}, "success.criteria"),
        ({"criteria": [{"attribute": "speed", "reach": 1}], "episodes_share": 0}, "episodes_share"),
    ],
)
def test_malformed_success_block_is_one_line(tmp_path, success, message):
    path = tmp_path / "t.yaml"
    path.write_text(yaml.safe_dump({"name": "t", "delta": {"speed": 1.0}, "success": success}))
    with pytest.raises(XNeuronError, match=message) as err:
        load_target(path)
    assert "\n" not in str(err.value) and "Value error" not in str(err.value)


def test_every_example_target_says_how_it_is_judged():
    for path in sorted(TARGETS.glob("*.yaml")):
        target = load_target(path)
        assert target.success is not None, path.name
        assert all(c.attribute in target.delta or c.keep_ratio is not None or c.keep_within is not None for c in target.success.criteria)


def suite_file(tmp_path: Path, **changes) -> Path:
    suite = {
        "name": "small",
        "env": "metadrive-like",
        "policy": "metadrive-like",
        "rollout": {"episodes": 2, "steps": 80, "seeds": [0, 1]},
        "repeats": 2,
        "behaviours": [str(TARGETS / "turn_left.yaml"), str(TARGETS / "decelerate.yaml")],
        "methods": [
            {"name": "Policy Dissection", "kind": "dissect"},
            {"name": "X-neuron w=1", "window": 1},
            {"name": "X-neuron K=2", "window": 1, "neurons": 2},
            {"name": "random", "kind": "random", "draws": 2},
            {"name": "PD faithful", "kind": "dissect", "faithful": True, "seeds": "first"},
            {"name": "X-neuron secant", "window": 1, "search": "secant", "seeds": "first"},
            {"name": "X-neuron screened", "window": 1, "screen": 4, "seeds": "first"},
        ],
        "top": 3,
        "edit": {"start": 40, "duration": 10, "episodes": 2, "max_iterations": 6, "heldout": 2},
        "paper": {"X-neuron w=1": {"turn_left": 1.0}},
    } | changes
    path = tmp_path / "suite.yaml"
    path.write_text(yaml.safe_dump(suite))
    return path


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> tuple[Path, dict]:
    tmp = tmp_path_factory.mktemp("evaluate")
    out = tmp / "out"
    return out, evaluate(suite_file(tmp), out)


def test_small_suite_fills_every_cell(small):
    out, result = small
    table = result["locating"]
    assert set(table) == {"Policy Dissection", "X-neuron w=1", "X-neuron K=2", "random", "PD faithful", "X-neuron secant", "X-neuron screened"}
    for method, row in table.items():
        assert set(row) == {"turn_left", "decelerate"}
        for cell in row.values():
            expected = {"X-neuron K=2": 1, "random": 6}.get(method, 3)
            assert len(cell["candidates"]) == expected
            assert cell["seeds"] == ([0] if method in ("PD faithful", "X-neuron secant", "X-neuron screened") else [0, 1])
            flat = [x for group in cell["groups"] for x in group]
            assert cell["success_rate"] == pytest.approx(np.mean(flat))
            assert cell["interval"]["low"] <= cell["success_rate"] <= cell["interval"]["high"]
            assert [np.mean(g) for g in cell["groups"]] == pytest.approx(cell["seed_rates"])
            assert all(1 <= c["iterations"] <= 6 for c in cell["candidates"])
            if method != "X-neuron secant":  # the bounded search stays inside its bound and on its sign
                assert all(abs(c["value"]) <= c["bound"] and not c["flipped"] for c in cell["candidates"])
    text = (out / "results.md").read_text()
    assert "| X-neuron w=1 |" in text and "nan" not in text and "(1.0)" in text  # the paper's figure beside ours
    assert "X-neuron w=1 − random" in text and "X-neuron w=1 − Policy Dissection" in text
    assert {(d["subtrahend"], d["behaviour"]) for d in result["contrasts"]} == {
        (m, b) for m in ("Policy Dissection", "random", "PD faithful", "X-neuron secant", "X-neuron screened") for b in ("turn_left", "decelerate")
    }
    # the screened row has its own store, screened for the suite's behaviours, and its candidates were branched
    screened = Store(out / "stores" / "s0" / "w1-screen4")
    made = InterveneInfo.read(screened)
    assert set(made.config["screen_targets"]) == {"turn_left", "decelerate"} and made.config["screen"] == 4
    names = RolloutInfo.read(screened).neuron_names
    for cell in table["X-neuron screened"].values():
        assert {names.index(n) for c in cell["candidates"] for n in c["neurons"]} <= set(made.branched)
    assert (out / "img" / "small-locating.png").stat().st_size > 5000


def test_random_draws_are_reproducible_and_from_the_eq5_pool(small):
    out, result = small
    store = Store(out / "stores" / "s0" / "w1", create=False)
    suite, _ = load_suite(suite_file(out.parent))
    method = next(m for m in suite.methods if m.kind == "random")
    draws = random_draws(store, method, 3, 0)
    assert draws == random_draws(store, method, 3, 0) and draws != random_draws(store, method, 3, 1)
    pool = set(random_pool(store).tolist())
    interp = store.group("interpret")
    alpha = 0.02 * interp["impact"][:].max()
    assert pool == {n for n in range(len(interp["impact"][:])) if interp["impact"][n] > alpha and interp["preference_factor"][n] > 0.1}
    assert all(j in pool and s in (-1, 1) for draw in draws for j, s in draw) and all(len({j for j, _ in d}) == 3 for d in draws)
    names = store.group("rollout").attrs["neuron_names"]
    got = [c["neurons"][0] for c in result["locating"]["random"]["turn_left"]["candidates"]]
    assert got == [names[j] for draw in draws for j, _ in draw]


def test_heldout_episodes_never_overlap_the_tuning_episodes(small):
    out, _ = small
    results = Store(out / "results", create=False)
    for seed in (0, 1):
        store = Store(out / "stores" / f"s{seed}" / "w1", create=False)
        tuning = set(int(s) for s in store.group("rollout")["episode_seeds"][:])
        cell = results.group(f"locating/X-neuron w=1/turn_left/s{seed}").attrs["result"]
        assert len(cell["heldout_seeds"]) == 2 and not tuning & set(cell["heldout_seeds"])


def test_a_seeds_variant_stores_share_one_rollout_equal_to_recording_it_anew(small, tmp_path):
    """Only the first variant store of a seed records the rollout; the others hold a copy of it, which is what
    recording it again with the same config gives, bit for bit."""
    out, _ = small
    suite, _ = load_suite(suite_file(out.parent))
    for seed in (0, 1):
        folders = sorted(p for p in (out / "stores" / f"s{seed}").iterdir() if p.is_dir() and not p.name.startswith("."))
        assert len(folders) >= 2
        digests = [tree_digest(f / "rollout") for f in folders]
        assert all(d == digests[0] for d in digests)  # a copy: the same files, down to the recorded times
    anew = Store(tmp_path / "anew")
    r = suite.rollout
    rollout(anew, RolloutConfig(env=suite.env, env_kwargs=suite.env_kwargs, episodes=r.episodes, steps=r.steps, seed=1), suite.policy)
    copied = Store(out / "stores" / "s1" / "w1", create=False)
    for name in ("activations", "attributes", "actions", "observations", "episode_seeds"):
        assert np.array_equal(anew.group("rollout")[name][...], copied.group("rollout")[name][...], equal_nan=True), name
    with pytest.raises(XNeuronError, match="already holds rollout"):
        copied.copy_step(anew, "rollout")


def test_every_store_of_a_suite_is_consolidated_when_it_ends(small):
    """The suite's stores defer refreshing their consolidated metadata while it runs; when it ends, a reader of
    the consolidated metadata (zarr's default, xarray) sees every group the members hold."""
    import zarr

    out, _ = small

    def groups(path: Path, consolidated: bool) -> set[str]:
        root = zarr.open_group(str(path), mode="r", use_consolidated=consolidated)
        return {name for name, _ in root.members(max_depth=None)}

    paths = [out / "results", *(p for p in (out / "stores").glob("s*/*") if not p.name.startswith("."))]
    assert len(paths) >= 5
    for path in paths:
        assert groups(path, True) == groups(path, False), path


def test_candidates_are_each_methods_own_ranking(small):
    out, result = small
    w1 = Store(out / "stores" / "s0" / "w1", create=False)
    ranked = w1.group("locate/turn_left")["ranking"][:3]
    names = w1.group("rollout").attrs["neuron_names"]
    assert [c["neurons"][0] for c in result["locating"]["X-neuron w=1"]["turn_left"]["candidates"]] == [names[j] for j in ranked]
    # Policy Dissection: nearest spectra to yaw_rate (turn_left asks most of it in std units), recomputed here
    pd = Store(out / "stores" / "s0" / "dissect", create=False)
    roll = pd.group("rollout")
    dist, _, _ = spectra(roll["activations"][:], roll["attributes"][:], 32)
    attrs = roll.attrs["attribute_names"]
    std = np.nanstd(roll["attributes"][:].reshape(-1, len(attrs)), axis=0)
    m = int(np.argmax([abs({"yaw_rate": 0.1, "heading": 0.05}.get(a, 0.0)) / s for a, s in zip(attrs, std)]))
    expected = [names[j] for j in np.argsort(dist[:, m], kind="stable")[:3]]
    assert [c["neurons"][0] for c in result["locating"]["Policy Dissection"]["turn_left"]["candidates"]] == expected


def test_dissection_edit_overwrites_and_is_judged_as_reported(small):
    """Rerun the reported Policy Dissection edit by hand on its held-out episodes: the activation equals the value,
    and the pass count matches."""
    out, result = small
    cell = result["locating"]["Policy Dissection"]["decelerate"]
    cand = cell["candidates"][0]
    store = Store(out / "stores" / "s0" / "dissect", create=False)
    roll = store.group("rollout")
    env, policy = open_from_store(store)
    j = roll.attrs["neuron_names"].index(cand["neurons"][0])
    target = load_target(TARGETS / "decelerate.yaml")
    base = np.full(policy.n_neurons, cand["base"])
    runner, used = EditRunner.fresh(env, policy, cell["heldout_seeds"], 40, 10, np.eye(policy.n_neurons)[j], 2, base=base)
    assert used == cell["heldout_seeds"]
    edited, failed = runner.run(cand["value"], 10)
    state, obs = runner.snapshots[0]
    env.restore(state)
    overwrite = np.full(policy.n_neurons, np.nan, np.float32)
    overwrite[j] = cand["base"] + cand["value"]
    _, acts = policy.act(obs, None, overwrite)
    assert acts[j] == np.float32(cand["base"] + cand["value"])
    passed = sum(passes(edited[e], runner.baselines[e], failed[e], target.success, roll.attrs["attribute_names"]) for e in range(2))
    assert passed == cand["episodes_passed"]
    env.close()


def test_rerun_is_a_cache_hit_and_same_seed_gives_same_results(small, tmp_path):
    out, result = small
    before = tree_digest(out / "results")
    timeless = lambda summary: {k: v for k, v in summary.items() if k != "seconds"}  # noqa: E731
    assert timeless(evaluate(suite_file(out.parent), out)) == timeless(result)
    assert tree_digest(out / "results") == before
    again = evaluate(suite_file(tmp_path), tmp_path / "out")
    assert json.dumps(again["locating"], sort_keys=True) == json.dumps(result["locating"], sort_keys=True)


def test_a_changed_setting_is_refused_and_update_recomputes_just_its_results(small, tmp_path):
    out, result = small
    copy = tmp_path / "small"  # where `evaluate --out-dir tmp_path` puts the suite named small
    shutil.copytree(out, copy)
    suite = yaml.safe_load(suite_file(tmp_path).read_text())
    changed = suite_file(tmp_path, methods=[m | {"draws": 1} if m.get("kind") == "random" else m for m in suite["methods"]])

    def finished() -> dict[str, str]:
        groups = {p.parent.relative_to(copy / "results").as_posix(): json.loads(p.read_text())["attributes"] for p in (copy / "results").rglob("zarr.json")}
        return {name: attrs["finished"] for name, attrs in groups.items() if "finished" in attrs}

    before = finished()
    proc = cli("evaluate", changed, "--out-dir", tmp_path)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr and len(messages(proc.stderr)) == 1
    assert "locating/random/" in proc.stderr and "--update" in proc.stderr
    assert finished() == before  # refused: nothing stored was touched
    again = evaluate(changed, copy, update=True)
    after = finished()
    redone = sorted(name for name in before if after[name] != before[name])
    assert redone == sorted(again["replaced"]) and len(redone) == 4  # 2 behaviours x 2 seeds of the random row
    assert all(name.startswith("locating/random/") for name in redone)
    assert all(len(cell["candidates"]) == 3 for cell in again["locating"]["random"].values())  # one draw of top 3
    assert {m: r for m, r in again["locating"].items() if m != "random"} == {m: r for m, r in result["locating"].items() if m != "random"}


def test_update_replaces_a_course_retune_made_with_other_settings_and_nothing_else(tmp_path):
    """Under ``evaluate --update`` a suite's store replaces its course re-tunes (``*.course``) made with other
    settings, and still refuses any other step whose settings changed (a stale rollout is the user's to delete)."""
    store = Store(tmp_path / "s")
    for name in ("locate/turn.course", "edit/turn.course", "locate/turn"):
        assert run_step(store, Step(name, {"candidates": 3}, lambda group, status: {})) == "new"
    updating = Store(tmp_path / "s", replace_stale=is_course_step)
    assert run_step(updating, Step("locate/turn.course", {"candidates": 5}, lambda group, status: {})) == "new"
    assert updating.replaced == ["locate/turn.course"]
    # the edit made from the old ranking went with it: the re-tune searches the new ranking, not a cached edit
    assert not updating.has("edit/turn.course")
    assert run_step(updating, Step("edit/turn.course", {"candidates": 3}, lambda group, status: {})) == "new"
    assert updating.group("locate/turn.course").attrs["config"] == {"candidates": 5}
    with pytest.raises(StaleStepError, match="candidates: 3 stored, 5 now"):
        run_step(updating, Step("locate/turn", {"candidates": 5}, lambda group, status: {}))
    assert updating.group("locate/turn").attrs["config"] == {"candidates": 3}  # refused: kept as it was


@pytest.mark.parametrize("row", ["random", "Policy Dissection"])
def test_a_control_rows_course_retune_goes_down_its_own_candidates(small, tmp_path, row):
    """The controls get an X-neuron row's budget on the course: their candidates (evoked first) are searched in
    turn, at most ``tune.candidates``, and the first that reaches is kept. Its first one is crippled (a bound
    of 1e-9 cannot move the car), so a budget of 1 misses and a budget of 3 passes over it; each candidate is
    checked against its search alone."""
    out, result = small
    suite, behaviours = load_suite(suite_file(tmp_path))
    method = next(m for m in suite.methods if m.name == row)
    store = Store(out / "stores" / "s0" / variant(method), create=False)
    target = next(b for b in behaviours if b.name == "decelerate")
    cands = result["locating"][row]["decelerate"]["candidates"]
    ordered = [c for c in cands if c["evoked"]] + [c for c in cands if not c["evoked"]]
    crippled = ordered[0] | {"bound": 1e-9, "value": 1e-9 * ordered[0]["sign"]}
    cell = {"candidates": [crippled] + [c | {"evoked": False} for c in ordered[1:]]}
    alone = [_search_one(suite, method, store, target, c, 40, 10) for c in cell["candidates"][:3]]
    assert alone[0][1] != "reached"
    one = _tuned_value(suite, method, store, target, cell, CourseTune(start=40, duration=10, candidates=1), None, False)
    assert one == (crippled, *alone[0])
    k = next((i for i, (_, status) in enumerate(alone) if status == "reached"), 0)
    assert k > 0, "neither of the next two candidates reaches: the test shows nothing"
    three = _tuned_value(suite, method, store, target, cell, CourseTune(start=40, duration=10, candidates=3), None, False)
    assert three == (cell["candidates"][k], *alone[k])


def test_the_smoke_course_retunes_down_two_candidates_and_keeps_its_window():
    suite, _ = load_suite(ROOT / "examples" / "evaluate" / "ant-mirror.yaml")
    assert suite.course.tune.candidates == 12
    smoke = reduced(suite).course
    assert smoke.tune.candidates == 2 and (smoke.tune.start, smoke.tune.duration) == (suite.course.tune.start, suite.course.tune.duration)
    assert (smoke.episodes, smoke.max_steps) == (1, 150)


def test_suite_errors_are_one_line(tmp_path):
    no_success = tmp_path / "plain.yaml"
    no_success.write_text(yaml.safe_dump({"name": "plain", "delta": {"speed": 1.0}}))
    with pytest.raises(XNeuronError, match="has no success block"):
        load_suite(suite_file(tmp_path, behaviours=[str(no_success)]))
    twice = [{"name": "A", "window": 1}, {"name": "A", "window": 2}]
    with pytest.raises(XNeuronError, match="both named 'A'"):
        load_suite(suite_file(tmp_path, methods=twice))
    with pytest.raises(XNeuronError, match="target file .* does not exist"):
        load_suite(suite_file(tmp_path, behaviours=["missing.yaml"]))
    with pytest.raises(XNeuronError, match="a dissect row's units are neurons, not features"):
        load_suite(suite_file(tmp_path, methods=[{"name": "A", "kind": "dissect", "units": "features"}]))
    with pytest.raises(XNeuronError, match="method 'F' edits features, but the control experiments steer with neuron rows only"):
        load_suite(suite_file(tmp_path, methods=[{"name": "F", "units": "features"}],
                              shared_control={"methods": ["F"], "commands": {"turn_left": "turn_left"}}))  # fmt: skip
    proc = cli("evaluate", suite_file(tmp_path, methods=[{"name": "A", "kind": "pca"}]), "--out-dir", tmp_path / "o")
    assert proc.returncode == 1 and "methods.0.kind" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "o").exists()


def test_markdown_of_several_suites_links_copied_plots_and_check_refuses_gaps(small, tmp_path):
    from xneuron_cli.experiments.tables import check_filled, write_markdown

    out, result = small
    preamble = tmp_path / "notes.md"
    preamble.write_text("# Results\n\nNotes by hand.\n")
    path = write_markdown([result], tmp_path / "docs" / "results.md", preamble)
    text = path.read_text()
    assert text.startswith("# Results") and "](img/results/small-locating.png)" in text
    assert (tmp_path / "docs" / "img" / "results" / "small-locating.png").read_bytes() == (out / "img" / "small-locating.png").read_bytes()
    check_filled(result)
    gap = json.loads(json.dumps(result))
    del gap["locating"]["X-neuron K=2"]["decelerate"]
    with pytest.raises(XNeuronError, match="no result for X-neuron K=2 on decelerate"):
        check_filled(gap)
    rows = [{"density": 0, "method": "original", "success_rate": 1.0, "total_cost": 0.0, "reward": 1.0, "commands": 0.0}]
    check_filled(result | {"shared_control": rows})
    with pytest.raises(XNeuronError, match="shared_control table has an empty cell"):
        check_filled(result | {"shared_control": [rows[0] | {"reward": None}]})
    with pytest.raises(XNeuronError, match="course table has an empty cell"):
        check_filled(result | {"course": []})


def test_shared_control_drives_with_each_methods_chosen_edits(small, tmp_path):
    """The commands each method drives with are its chosen candidates' edits, and the drive rows fill."""
    from xneuron_cli.experiments.control import chosen, evaluate_control, method_commands

    out, result = small
    suite, _ = load_suite(suite_file(out.parent))
    stores = {k: Store(out / "stores" / "s0" / k, create=False) for k in ("dissect", "w1")}
    names = {"turn_left": "turn_left", "decelerate": "decelerate"}
    table = result["locating"]
    x = method_commands(suite, suite.methods[1], stores["w1"], table, names)
    pick = chosen(table["X-neuron w=1"]["turn_left"])
    assert [(e.neuron, e.value, e.mode) for e in x.commands["turn_left"].edits] == [(pick["neurons"][0], pick["value"], "add")]
    pd = method_commands(suite, suite.methods[0], stores["dissect"], table, names)
    pick = chosen(table["Policy Dissection"]["decelerate"])
    assert pd.commands["decelerate"].edits[0].mode == "set"
    assert pd.commands["decelerate"].edits[0].value == pytest.approx(pick["base"] + pick["value"])
    # a K-set's command edits every member by the common scale times its linear estimate i * c_n
    w1 = stores["w1"]
    located = w1.group("locate/turn_left.k2").attrs["set"]
    k2 = method_commands(suite, suite.methods[2], w1, table, names).commands["turn_left"].edits
    scale, magnitude = table["X-neuron K=2"]["turn_left"]["candidates"][0]["value"], w1.group("intervene").attrs["magnitude"]
    assert [e.value for e in k2] == pytest.approx([scale * magnitude * c for c in located["coefficient"]])

    block = {"methods": ["Policy Dissection", "X-neuron w=1"], "commands": names, "densities": [0], "episodes": 1, "max_steps": 40}
    suite = suite.model_copy(update={"shared_control": SharedControl(**block)})
    rows = evaluate_control(suite, "shared_control", stores, table, Store(tmp_path / "results"))
    assert [r["method"] for r in rows] == ["original", "Policy Dissection", "X-neuron w=1"]
    assert rows[0]["commands"] == 0 and all(r["episodes"] == 1 for r in rows)
    bad = suite.model_copy(update={"shared_control": SharedControl(**(block | {"methods": ["PCA"]}))})
    with pytest.raises(XNeuronError, match="names method 'PCA'"):
        evaluate_control(bad, "shared_control", stores, table, Store(tmp_path / "results2"))


@pytest.mark.slow
def test_suites_run_at_once_give_what_each_gives_alone(small, tmp_path):
    """``evaluate --jobs 2``: two suites, each in its own process, give the results each gives alone."""
    from xneuron_cli.experiments.suites import evaluate_suites

    _, alone = small
    for d in "abc":
        (tmp_path / d).mkdir()
    paths = [suite_file(tmp_path / "a", name="small"), suite_file(tmp_path / "b", name="small-b")]
    summaries = evaluate_suites(paths, tmp_path / "out", jobs=2)
    assert [s["suite"] for s in summaries] == ["small", "small-b"]
    for s in summaries:
        assert json.dumps(s["locating"], sort_keys=True) == json.dumps(alone["locating"], sort_keys=True)
        assert (Path(s["out"]) / "results.md").exists()
    bad = suite_file(tmp_path / "c", name="small-c", behaviours=[str(tmp_path / "missing.yaml")])
    with pytest.raises(XNeuronError, match="missing.yaml"):
        evaluate_suites([suite_file(tmp_path / "a", name="small-new"), bad], tmp_path / "out", jobs=2)
    assert not (tmp_path / "out" / "small-new").exists()  # a bad suite is refused before any runs


def test_units_rows_edit_features_steering_vectors_and_random_directions(tmp_path):
    """X-feature, steering-vector and random-direction rows: each has its own store of its units, its candidates are
    its units (a steering row's, the behaviour's own vectors), and each is contrasted with the random directions.
    The suite's ``features`` block sets the X-feature row's autoencoders."""
    methods = [{"name": "X-neuron w=1", "window": 1}, {"name": "X-feature", "window": 1, "units": "features"},
               {"name": "steering", "window": 1, "units": "steering"}, {"name": "random direction", "kind": "random", "units": "random", "draws": 1}]  # fmt: skip
    out = tmp_path / "out"
    sae = {"expansion": 2, "epochs": 20}
    result = evaluate(suite_file(tmp_path, methods=methods, rollout={"episodes": 2, "steps": 80, "seeds": [0]}, features=sae), out)
    stores = {m: Store(out / "stores" / "s0" / v, create=False) for m, v in
              (("X-feature", "w1-features"), ("steering", "w1-steering"), ("random direction", "w1-random"))}  # fmt: skip
    assert InterveneInfo.read(stores["X-feature"]).config["units"] == "features"
    made = stores["X-feature"].group("features")
    assert {k: made.attrs["config"][k] for k in sae} == sae
    sizes = RolloutInfo.read(stores["X-feature"]).layer_sizes
    assert [made["decoder_0"].shape[0], made["decoder_1"].shape[0]] == [2 * sizes[0], 2 * sizes[1]]
    for method, prefix in (("X-feature", "f"), ("steering", "s"), ("random direction", "r")):
        for behaviour, cell in result["locating"][method].items():
            units = [n for c in cell["candidates"] for n in c["neurons"]]
            assert units and all(u[0] == prefix for u in units)  # the row's own units, by name
            if method == "steering":
                assert sorted(units) == [f"s0:{behaviour}", f"s1:{behaviour}"]
    pairs = {(d["minuend"], d["subtrahend"]) for d in result["contrasts"]}
    assert {("X-feature", "random direction"), ("steering", "random direction"), ("X-neuron w=1", "random direction"),
            ("X-feature", "X-neuron w=1"), ("steering", "X-neuron w=1")} <= pairs
    # the units comparison, checked against the stores and cells by hand
    summary = {r["method"]: r for r in result["units"]}
    assert list(summary) == ["X-neuron w=1", "X-feature", "steering", "random direction"]
    for method, store in stores.items():
        pf = store.read("interpret", "preference_factor")
        assert summary[method]["per_seed"] == [len(pf)] and summary[method]["preference_factor"] == pytest.approx(np.percentile(pf, [25, 50, 75]))
    names = list(stores["X-feature"].group("features").attrs["unit_names"])
    d, a = stores["X-feature"].read("features", "directions").astype(np.float64), RolloutInfo.read(stores["X-feature"]).mean_abs_activation
    offsets = [abs(c["value"]) * np.linalg.norm(d[names.index(c["neurons"][0])]) / a for cell in result["locating"]["X-feature"].values()
               for c in cell["candidates"] if c["evoked"]]  # fmt: skip (one seed: the cells hold all its candidates)
    assert summary["X-feature"]["evoking"] == len(offsets)
    if offsets:
        assert summary["X-feature"]["offset"] == pytest.approx(np.percentile(offsets, [25, 50, 75]))
    assert "the units compared" in (out / "results.md").read_text()
