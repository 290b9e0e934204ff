"""Sparse-autoencoder features as units (``xneuron features``, ``intervene --units features``): the SAE against known
sparse factors, the unit model against the neuron path, and a feature edit replayed by ``play``."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from helpers import cli
from xneuron_cli.commands.files import commands_from_store
from xneuron_cli.commands.play import Setup, play_script
from xneuron_cli.config import EditConfig, FeaturesConfig, InterveneConfig, RolloutConfig, Target
from xneuron_cli.errors import XNeuronError
from xneuron_cli.method.edit import edit
from xneuron_cli.method.features import features, train_sae
from xneuron_cli.method.interpret import interpret
from xneuron_cli.method.intervene import intervene, intervene_moment
from xneuron_cli.method.locate import locate
from xneuron_cli.method.rollout import rollout
from xneuron_cli.sim.pair import open_from_store
from xneuron_cli.sim.snapshots import moment_snapshot
from xneuron_cli.store import Store
from xneuron_cli.store.records import FeaturesInfo, RolloutInfo

CHEETAH = "gym:HalfCheetah-v5"
SMALL = FeaturesConfig(expansion=2, k=8, epochs=100)
SPEED_UP = Target(name="speed_up", delta={"speed": 1.0})


def sparse_data(seed: int, d: int = 32, factors: int = 24, rows: int = 4000, active: int = 3):
    """Rows made of ``active`` of ``factors`` unit directions each, with positive weights, and a little noise."""
    rng = np.random.default_rng(seed)
    f = rng.normal(size=(factors, d))
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    codes = np.zeros((rows, factors))
    for row in codes:
        row[rng.choice(factors, active, replace=False)] = rng.uniform(1, 3, active)
    return f, (codes @ f + 0.01 * rng.normal(size=(rows, d))).astype(np.float32)


def test_the_sae_recovers_known_sparse_factors():
    factors, x = sparse_data(0)
    sae = train_sae(x, width=48, k=3, epochs=30, seed=0)
    cosine = factors @ sae.decoder.T  # both have unit rows
    assert cosine.max(axis=1).min() > 0.9  # every true factor has a decoder row along it
    z = sae.encode(x)
    assert (np.count_nonzero(z, axis=1) <= 3).all()
    residual = ((x - sae.decode(z)) ** 2).sum() / ((x - x.mean(axis=0)) ** 2).sum()
    assert residual < 0.1
    again = train_sae(x[:500], width=48, k=3, epochs=2, seed=0)
    other = train_sae(x[:500], width=48, k=3, epochs=2, seed=1)
    np.testing.assert_array_equal(again.decoder, train_sae(x[:500], width=48, k=3, epochs=2, seed=0).decoder)  # bit for bit
    assert not np.array_equal(again.decoder, other.decoder)


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    """A rollout with its features, intervened on the features; and the same rollout intervened on the neurons."""
    tmp = tmp_path_factory.mktemp("features")
    store = Store(tmp / "features")
    rollout(store, RolloutConfig(env=CHEETAH, episodes=2, steps=60, seed=0), "halfcheetah-forward")
    features(store, SMALL)
    intervene(store, InterveneConfig(window=1, repeats=2, units="features"))
    interpret(store)
    return store


def test_features_are_the_sae_units_of_each_layer_scaled_by_their_typical_activation(stores):
    store = stores
    info, made = RolloutInfo.read(store), FeaturesInfo.read(store)
    acts = store.read("rollout", "activations").reshape(-1, 512)
    directions, typical = store.read("features", "directions"), store.read("features", "typical")
    assert directions.shape == (len(made.unit_names), 512) and set(made.layers) == {"0", "1"}
    mean_abs = float(np.abs(acts).mean())
    assert made.mean_abs_activation == pytest.approx(mean_abs, rel=1e-6)
    for k, name in enumerate(made.unit_names):
        layer, j = map(int, name[1:].split(":"))
        lo = 256 * layer
        outside = np.delete(directions[k], np.arange(lo, lo + 256))
        assert not outside.any()  # a unit lives in one layer
        decoder = store.read("features", f"decoder_{layer}")[j]
        np.testing.assert_allclose(directions[k, lo : lo + 256], decoder * typical[k] / mean_abs, rtol=1e-5)
    for layer in (0, 1):  # the stored quality, recomputed from the stored dictionary by numpy alone
        x = acts[:, 256 * layer : 256 * layer + 256]
        enc, enc_b = store.read("features", f"encoder_{layer}"), store.read("features", f"encoder_bias_{layer}")
        dec, dec_b = store.read("features", f"decoder_{layer}"), store.read("features", f"decoder_bias_{layer}")
        pre = np.maximum((x - dec_b) @ enc + enc_b, 0)
        z = np.where(pre >= np.sort(pre, axis=1)[:, -8:-7], pre, 0)
        ev = 1 - ((x - (z @ dec + dec_b)) ** 2).sum() / ((x - x.mean(axis=0)) ** 2).sum()
        q = made.layers[str(layer)]
        assert q["explained_variance"] == pytest.approx(ev, abs=1e-3) and q["mean_l0"] == pytest.approx(8.0)
        assert q["dead"] == 512 - sum(n.startswith(f"f{layer}:") for n in made.unit_names)
    assert info.layer_sizes == [256, 256]


def test_one_hot_units_give_the_neurons_deltas_bit_for_bit(stores):
    store = stores
    env, pol = open_from_store(store)
    episode = store.group("rollout")
    magnitude = 10 * RolloutInfo.read(store).mean_abs_activation
    snap = moment_snapshot(env, episode, 0, 20)
    plain = intervene_moment(env, pol, episode, 0, 20, magnitude, 2, snapshot=snap)
    one_hot = intervene_moment(env, pol, episode, 0, 20, magnitude, 2, snapshot=snap, directions=np.eye(512, dtype=np.float32))
    np.testing.assert_array_equal(plain, one_hot)
    unbatched = intervene_moment(env, pol, episode, 0, 20, magnitude, 2, lockstep=False, snapshot=snap,
                                 directions=np.eye(512, dtype=np.float32)[:40], neurons=[3, 17, 39])  # fmt: skip
    np.testing.assert_array_equal(unbatched[[3, 17, 39]], plain[[3, 17, 39]])
    env.close()


def test_the_features_store_locates_and_edits_features_and_play_replays_the_edit(stores, tmp_path):
    store = stores
    names = FeaturesInfo.read(store).unit_names
    delta = store.read("intervene", "delta")
    assert delta.shape[2] == len(names) and not np.isnan(delta).any()
    ds = store.dataset("interpret")
    assert list(ds.feature.values) == names and ds.impact.dims == ("feature",)
    ranked = locate(store, SPEED_UP)
    assert ranked.candidates[0]["neuron"] in names
    result = edit(store, SPEED_UP, EditConfig(episodes=2, max_iterations=4, start=30, duration=10, heldout=2))
    assert result.neuron in names and len(result.edits) == 256  # a feature's direction over its layer's neurons
    assert result.label() == f"unit {result.neuron} + {result.value:.3g}" and f"unit {result.neuron} +=" in result.sentence()
    k = names.index(result.neuron)
    v = store.read("features", "directions")[k]
    layer = int(result.neuron[1:].split(":")[0])
    for n, value in result.edits.items():
        assert int(n.split(":")[0]) == layer and value == result.value * float(v[int(n.split(":")[0]) * 256 + int(n.split(":")[1])])
    # the commands file made from it, played as the rollout's episode 0 from the edit's start, gives the edit's own trace
    commands = tmp_path / "commands.yaml"
    commands.write_text(yaml.safe_dump(commands_from_store(store, [SPEED_UP.name]).model_dump(mode="json")))
    script = tmp_path / "script.yaml"
    script.write_text(yaml.safe_dump([{"command": "speed_up", "start": 30, "end": 40}]))
    _, _, traces = play_script(Setup(CHEETAH, {}, "halfcheetah-forward", commands, 0, 40, script), tmp_path / "play.json")
    played = np.load(traces)["attributes"]
    edited = store.read("edit/speed_up", "trace_edited")
    assert result.episodes == 2 and edited.shape[1] == 10
    np.testing.assert_array_equal(played[30:40], edited[0])  # bit for bit
    np.testing.assert_array_equal(played[:30], store.read("rollout", "attributes")[0, :30])
    assert not np.array_equal(played[30:40], store.read("rollout", "attributes")[0, 30:40])  # and the edit did act


def test_bad_unit_requests_are_one_line_errors(stores, tmp_path):
    bare = Store(tmp_path / "bare")
    rollout(bare, RolloutConfig(env=CHEETAH, episodes=1, steps=20, seed=0), "halfcheetah-forward")
    with pytest.raises(XNeuronError, match="has no features to intervene on; run the features step first"):
        intervene(bare, InterveneConfig(units="features"))
    with pytest.raises(XNeuronError, match="the screen works on neurons only"):
        intervene(stores, InterveneConfig(window=1, repeats=2, units="features", screen=4))
    with pytest.raises(XNeuronError, match="not one of this store's .* units .*: it intervened on features"):
        edit(stores, SPEED_UP, EditConfig(neuron="0:3", value=1.0, episodes=1))
    done = cli("features", "--store", tmp_path / "bare", "--layers", "7")
    assert done.returncode != 0 and "no layer 7" in done.stderr and "Traceback" not in done.stderr
    done = cli("features", "--store", tmp_path / "bare", "--layers", "1", "--expansion", "1", "--epochs", "3", check=True)
    made = FeaturesInfo.read(Store(tmp_path / "bare"))
    assert set(made.layers) == {"1"} and all(n.startswith("f1:") for n in made.unit_names)
    assert f"layer 1: 256 features, explained variance {made.layers['1']['explained_variance']:.3f}" in done.stdout
