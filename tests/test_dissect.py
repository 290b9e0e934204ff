"""The Policy Dissection baseline: spectra of known signals, and an independent per-pair distance."""

import numpy as np
import pytest

from xneuron_cli.config import RolloutConfig
from xneuron_cli.baselines.dissect import spectra, stft
from xneuron_cli.sim.units import Runtime


def test_stft_of_a_sinusoid_peaks_at_its_bin():
    t = np.arange(128)
    spec = np.abs(stft(np.sin(2 * np.pi * t / 8), 32))  # period 8 in a window of 32: bin 4
    assert spec.shape == (7, 17) and np.all(np.argmax(spec, axis=1) == 4)


def test_matching_and_sign_on_signals_with_known_spectra():
    t = np.arange(160)
    fast, slow = np.sin(2 * np.pi * t / 8), np.sin(2 * np.pi * t / 32)
    rng = np.random.default_rng(0)
    acts = np.stack([fast, -fast, slow, rng.normal(size=t.size)], axis=1)[None]  # (S=1, T, N=4)
    attrs = np.stack([3.0 * fast + 1.0, 0.1 * slow], axis=1)[None]  # (S=1, T, M=2): other units and offsets
    dist, sign, dominant = spectra(acts, attrs, 32)
    assert list(dominant) == [4, 1]
    assert dist[0, 0] == pytest.approx(0.0, abs=1e-9) and dist[1, 0] == pytest.approx(0.0, abs=1e-9)
    assert dist[2, 1] == pytest.approx(0.0, abs=1e-9) and dist[3, 0] > 0.1
    assert (sign[0, 0], sign[1, 0], sign[2, 1]) == (1, -1, 1)


def test_distance_equals_a_direct_loop(tmp_path, walker_npz):
    from xneuron_cli.baselines.dissect import dissect
    from xneuron_cli.method.rollout import rollout
    from xneuron_cli.store import Store

    store = Store(tmp_path / "d")
    rollout(store, RolloutConfig(env="gym:Walker2d-v5", episodes=2, steps=64, seed=1), str(walker_npz))
    result = dissect(store)
    assert result.ran == "new" and len(result["matches"]) == len(store.group("rollout").attrs["attribute_names"]) == 20
    roll = store.group("rollout")
    h, a = roll["activations"][:].astype(np.float64), roll["attributes"][:]
    z = lambda x: (x - x.mean()) / (x.std() if x.std() > 0 else 1.0)  # noqa: E731
    for n, m in [(0, 0), (300, 5), (511, 14)]:
        total, count = 0.0, 0
        for s in range(2):
            sh, sa = np.abs(stft(z(h[s, :, n]), 32)), np.abs(stft(z(a[s, :, m]), 32))
            total += ((sh - sa) ** 2).sum()
            count += sh.size
        assert store.group("dissect")["distance"][n, m] == pytest.approx(np.sqrt(total / count), rel=1e-9)
    assert dissect(store).cached
    rollout(store, RolloutConfig(env="gym:Walker2d-v5", episodes=1, steps=64, seed=1), str(walker_npz), Runtime(force=True))
    assert "dissect" not in store.root  # a forced rollout drops what was made from it


def test_episodes_of_their_own_lengths_pool_frames_and_too_short_ones_are_left_out():
    """A walker that falls early has a short, NaN-padded episode: it must not cut the others down."""
    from xneuron_cli.errors import XNeuronError

    rng = np.random.default_rng(3)
    acts, attrs = rng.normal(size=(3, 96, 5)), rng.normal(size=(3, 96, 2))
    lengths = [96, 64, 20]  # the third is shorter than the window
    for s, n in enumerate(lengths):
        acts[s, n:], attrs[s, n:] = np.nan, np.nan
    dist, _, _ = spectra(acts, attrs, 32)
    z = lambda x: (x - x.mean()) / x.std()  # noqa: E731
    for n, m in [(0, 0), (4, 1)]:
        total, count = 0.0, 0
        for s in range(2):
            sh, sa = np.abs(stft(z(acts[s, : lengths[s], n]), 32)), np.abs(stft(z(attrs[s, : lengths[s], m]), 32))
            total += ((sh - sa) ** 2).sum()
            count += sh.size
        assert dist[n, m] == pytest.approx(np.sqrt(total / count), rel=1e-12)
    with pytest.raises(XNeuronError, match="shorter than the STFT window 32"):
        spectra(acts[2:], attrs[2:], 32)


def test_faithful_stft_equals_scipys_centred_stft():
    """The original's librosa.stft(n_fft=32) (hop 8, centred, zero-padded, periodic Hann): scipy's stft with
    the same settings is the same transform scaled by 1 / sum(window)."""
    signal = pytest.importorskip("scipy.signal")
    from xneuron_cli.baselines.dissect import centred_stft

    x = np.random.default_rng(3).normal(size=203)
    ours = centred_stft(x)
    _, _, ref = signal.stft(x, window="hann", nperseg=32, noverlap=24, nfft=32, boundary="zeros", padded=False, detrend=False)
    window = signal.get_window("hann", 32)
    assert ours.shape == ref.shape == (17, 1 + 203 // 8)
    np.testing.assert_allclose(ours / window.sum(), ref, rtol=1e-10, atol=1e-12)


def test_faithful_matching_on_signals_with_known_spectra():
    from xneuron_cli.baselines.dissect import faithful_spectra

    t = np.arange(120)
    fast, slow = np.sin(2 * np.pi * t / 8) + 0.5, np.sin(2 * np.pi * t / 32)
    acts = np.stack([fast, -fast, 2 * slow, slow], axis=1)[None]  # raw traces: scale matters, unlike the default
    dist, sign = faithful_spectra(acts, np.stack([fast, slow], axis=1)[None])
    assert dist[0, 0] == pytest.approx(0.0, abs=1e-9) and dist[3, 1] == pytest.approx(0.0, abs=1e-9)
    assert dist[2, 1] > 1.0 and np.argmin(dist[:, 1]) == 3  # twice the amplitude is a worse match here
    assert (sign[0, 0], sign[1, 0]) == (1, -1)
