"""The bounded edit search on real simulators: batched equals one at a time, the bound holds, candidates are
tried down the ranking, held-out episodes are fresh, sustained edits run to the episode's end."""

from __future__ import annotations

import json

import numpy as np
import pytest

from helpers import ANT_KWARGS, cli
from xneuron_cli.config import EditConfig, InterveneConfig, LocateConfig, RolloutConfig, Target
from xneuron_cli.method.edit import edit
from xneuron_cli.method.runner import EditRunner
from xneuron_cli.method.interpret import interpret
from xneuron_cli.method.intervene import intervene
from xneuron_cli.method.locate import locate, ranking
from xneuron_cli.method.rollout import rollout
from xneuron_cli.sim.pair import open_from_store
from xneuron_cli.store import Store

FASTER = Target(name="faster", delta={"speed": 0.5})


@pytest.fixture(scope="module")
def walker(tmp_path_factory, walker_npz):
    store = Store(tmp_path_factory.mktemp("walker-edit") / "run")
    rollout(store, RolloutConfig(env="gym:Walker2d-v5", episodes=3, steps=60, seed=1), str(walker_npz))
    intervene(store, InterveneConfig(window=1, repeats=2, seed=1))
    interpret(store)
    return store


def _batched_equals_one_at_a_time(store: Store, neuron: int, values: list[float], start: int, duration: int) -> None:
    """Lockstep rows equal one branch at a time; so do rows remembered by a memo two runners (two env instances)
    share, for a value repeated within a batch and across runners."""
    env, policy = open_from_store(store)
    other_env, other_policy = open_from_store(store)
    memo: dict = {}
    try:
        direction = np.eye(policy.n_neurons)[neuron]
        runs = [EditRunner.from_rollout(env, policy, store.group("rollout"), [0, 1], start, duration, direction, batched=b)
                for b in (True, False)]  # fmt: skip
        batched, single = (r.evaluate(values) for r in runs)
        first = EditRunner.from_rollout(env, policy, store.group("rollout"), [0, 1], start, duration, direction, memo=memo)
        remembered = first.evaluate([*values, values[0]])
        assert len(memo) == 2 * len(values)  # one entry per (episode, distinct value)
        second = EditRunner.from_rollout(other_env, other_policy, store.group("rollout"), [1, 0], start, duration, direction, memo=memo)
        again = second.evaluate(values[::-1])
        assert len(memo) == 2 * len(values)  # every row found: nothing ran again
    finally:
        env.close()
        other_env.close()
    for a, b, c, d in zip(batched, single, remembered, again[::-1]):
        for got in (a, c):
            np.testing.assert_array_equal(got.traces, b.traces)
            np.testing.assert_array_equal(got.change, b.change)
            assert (got.ended, got.failed) == (b.ended, b.failed)
        np.testing.assert_array_equal(d.traces, b.traces[::-1])  # the second runner's episodes in the other order
    np.testing.assert_array_equal(remembered[-1].traces, single[0].traces)


def test_batched_grid_equals_one_at_a_time_on_ant(tmp_path, ant_npz):
    store = Store(tmp_path / "ant")
    rollout(store, RolloutConfig(env="gym:Ant-v4", env_kwargs=ANT_KWARGS, episodes=2, steps=40, seed=0), str(ant_npz))
    _batched_equals_one_at_a_time(store, 300, [0.5, 2.0, -4.0, 30.0], start=10, duration=25)


def test_batched_grid_equals_one_at_a_time_on_driving(tmp_path):
    store = Store(tmp_path / "drive")
    rollout(store, RolloutConfig(env="metadrive-like", episodes=2, steps=40, seed=0), "metadrive-like")
    _batched_equals_one_at_a_time(store, 87, [1.0, 7.5, -3.0], start=10, duration=10)


def test_the_search_stays_in_its_bound_and_judges_on_fresh_episodes(walker):
    locate(walker, FASTER)
    result = edit(walker, FASTER, EditConfig(start=10, duration=20, episodes=2, heldout=3))
    bound = result["bound"]
    assert bound > 0 and all(abs(h["value"]) <= bound for h in result["history"])
    assert result["status"] in ("reached", "not_reached") and np.sign(result["value"]) == result["sign"]
    seeds = set(int(s) for s in walker.group("rollout")["episode_seeds"][:])
    assert len(result["heldout_seeds"]) == result["heldout_episodes"] == 3 and not seeds & set(result["heldout_seeds"])
    assert set(result["heldout_change"]) == set(result["achieved_change"]) and result["heldout_share"] is not None
    assert result["edits"] == {result["neuron"]: result["value"]}


def test_an_unreachable_target_goes_down_the_ranking_and_says_so(walker):
    tiny = Target(name="faster_tiny", delta={"speed": 0.5})
    locate(walker, tiny)
    result = edit(walker, tiny, EditConfig(start=10, duration=10, episodes=2, bound=1e-4, candidates=3, heldout=1, max_iterations=2))
    assert result["status"] == "not_reached" and len(result["tried"]) == 3
    assert [t["rank"] for t in result["tried"]] == [1, 2, 3] and all(t["status"] == "not_reached" for t in result["tried"])
    assert [t["neuron"] for t in result["tried"]] == [c["neuron"] for c in ranking(walker, "faster_tiny", 3)["candidates"]]
    best = min(result["tried"], key=lambda t: abs(t["share"] - 1))
    assert result["neuron"] == best["neuron"] and abs(result["value"]) <= 1e-4


def test_a_sustained_edit_runs_to_the_episodes_end(walker, tmp_path):
    target = tmp_path / "faster.yaml"
    target.write_text("name: faster_held\ndelta: {speed: 0.3}\n")
    proc = cli("edit", "--store", walker.path, "--target", target, "--start", "20", "--duration", "end", "--heldout", "2",
               "--max-iterations", "3", "--json", check=True)  # fmt: skip
    result = json.loads(proc.stdout)
    assert result["duration"] == 40 and result["status"] in ("reached", "not_reached")
    assert set(result["steady_change"]) == set(result["achieved_change"]) and len(result["tried"]) >= 1
    text = cli("edit", "--store", walker.path, "--target", target, "--start", "20", "--duration", "end", "--heldout", "2",
               "--max-iterations", "3", check=True).stdout  # fmt: skip
    assert "cache hit" in text
    bad = cli("edit", "--store", walker.path, "--target", target, "--duration", "forever")
    assert bad.returncode != 0 and "not a number of steps or 'end'" in bad.stderr and "Traceback" not in bad.stderr


def test_commands_from_a_sustained_edit_and_from_a_set(walker, tmp_path):
    from xneuron_cli.commands.agent import SUSTAINED, CommandedAgent
    from xneuron_cli.commands.files import commands_from_store
    from xneuron_cli.commands.play import load_script

    long = Target(name="faster_long", delta={"speed": 0.3})
    locate(walker, long)
    held = edit(walker, long, EditConfig(start=20, duration="end", heldout=1, max_iterations=2))
    pair = Target(name="faster_pair", delta={"speed": 0.5})
    locate(walker, pair, LocateConfig(neurons=2))
    together = edit(walker, pair, EditConfig(start=10, duration=10, heldout=1, max_iterations=2))
    commands = commands_from_store(walker, ["faster_long", "faster_pair"])
    sustained, short = commands.commands["faster_long"], commands.commands["faster_pair"]
    assert sustained.sustained and not short.sustained and held["duration"] == 40
    assert {e.neuron: e.value for e in short.edits} == pytest.approx(together["edits"]) and len(short.edits) == len(together["edits"])
    env, policy = open_from_store(walker)
    env.close()
    agent = CommandedAgent(policy, commands)
    agent.trigger("faster_long")
    assert agent.remaining == SUSTAINED
    agent.trigger("faster_pair")
    assert agent.remaining == 10  # another command replaces a sustained one
    script = tmp_path / "s.yaml"
    script.write_text("- {command: faster_long, start: 5}\n")
    assert load_script(script, commands, 60) == [("faster_long", 5, 60)]
