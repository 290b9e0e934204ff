"""The Policy Dissection baseline (the paper's comparison), written from its description.

For every neuron n and attribute m, the short-time Fourier transform (window 32) of the activation trace
h_n and of the attribute trace a_m of the same rollout episodes; the neuron matched to an attribute is the
one whose magnitude spectrogram is nearest the attribute's, and the phase difference at the attribute's
dominant frequency gives the sign. Traces are standardised per episode first, so the match is about shape
in time, not units. It is a correlation analysis: nothing is intervened on.
"""

from __future__ import annotations

import numpy as np

from xneuron_cli.errors import XNeuronError
from xneuron_cli.store import Store, to_jsonable

DEFAULT_WINDOW = 32


def stft(traces: np.ndarray, window: int) -> np.ndarray:
    """Hann-windowed STFT with hop window/2 along axis 0 of ``traces (T, ...)``: ``(frames, window//2+1, ...)``."""
    t = traces.shape[0]
    if t < window:
        raise XNeuronError(f"episodes of {t} steps are shorter than the STFT window {window}; use longer episodes or --window")
    hop = window // 2
    starts = np.arange(0, t - window + 1, hop)
    frames = np.stack([traces[s : s + window] for s in starts])  # (F, window, ...)
    taper = np.hanning(window).reshape(1, window, *([1] * (traces.ndim - 1)))
    return np.fft.rfft(frames * taper, axis=1)


def _standardise(x: np.ndarray) -> np.ndarray:
    std = x.std(axis=0, keepdims=True)
    return (x - x.mean(axis=0, keepdims=True)) / np.where(std > 0, std, 1.0)


def spectra(activations: np.ndarray, attributes: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distances (N, M), signs (N, M) and dominant frequency bins (M,) over episodes ``(S, T, .)``.

    Each episode is transformed over its own length (an agent that fell early has a shorter one, NaN
    padded) and the frames of all episodes are pooled; episodes shorter than the window are left out.
    """
    lengths = (~np.isnan(attributes).any(axis=2)).sum(axis=1)
    used = [s for s in range(len(lengths)) if lengths[s] >= window]
    if not used:
        stft(attributes[0, : int(lengths.max())], window)  # raises the one-line "shorter than the window" error
    h = np.concatenate([stft(_standardise(activations[s, : lengths[s]].astype(np.float64)), window) for s in used])  # (F, K, N)
    a = np.concatenate([stft(_standardise(attributes[s, : lengths[s]]), window) for s in used])  # (F, K, M)
    mag_h, mag_a = np.abs(h), np.abs(a)
    # ||mag_h[..., n] - mag_a[..., m]||^2 summed over frames and bins, for every (n, m) at once
    hh = (mag_h**2).sum(axis=(0, 1))
    aa = (mag_a**2).sum(axis=(0, 1))
    cross = np.einsum("fkn,fkm->nm", mag_h, mag_a)
    count = mag_h.shape[0] * mag_h.shape[1]
    dist = np.sqrt(np.maximum(hh[:, None] + aa[None, :] - 2.0 * cross, 0.0) / count)
    dominant = 1 + np.argmax(mag_a[:, 1:, :].mean(axis=0), axis=0)  # (M,), DC left out
    sign = _signs(h, a, dominant)
    return dist, sign, dominant


def _signs(h: np.ndarray, a: np.ndarray, dominant: np.ndarray) -> np.ndarray:
    """+1 where the neuron is in phase with the attribute at the attribute's dominant frequency, else -1."""
    n, m = h.shape[2], a.shape[2]
    sign = np.ones((n, m), np.int8)
    for j in range(m):
        k = int(dominant[j])
        cross = (h[:, k, :] * np.conj(a[:, k, j])[:, None]).sum(axis=0)  # (N,)
        sign[:, j] = np.where(np.real(cross) >= 0, 1, -1)
    return sign


def dissect(store: Store, window: int = DEFAULT_WINDOW, force: bool = False) -> tuple[dict, str]:
    """Match every attribute to its nearest neuron by spectrum into ``store/dissect``."""
    rollout = store.group("rollout")
    with store.writing("dissect"):
        group, status = store.begin("dissect", {"window": window, "rollout": rollout.attrs["config"]}, force)
        if status != "cached":
            dist, sign, dominant = spectra(rollout["activations"][:], rollout["attributes"][:], window)
            for name, values, dtype in (("distance", dist, "float64"), ("sign", sign, "int8"), ("dominant_bin", dominant, "int64")):
                store.array(group, name, values.shape, values.shape, dtype, 0)[...] = values
            store.complete("dissect")
    return matches(store), status


def matches(store: Store) -> dict:
    """For each attribute, its matched neuron (smallest spectral distance) and the sign, as ``dissect --json``."""
    group, rollout = store.group("dissect"), store.group("rollout")
    names, attrs = rollout.attrs["neuron_names"], rollout.attrs["attribute_names"]
    dist, sign = group["distance"][:], group["sign"][:]
    best = np.argmin(dist, axis=0)
    return to_jsonable(
        {
            "window": group.attrs["config"]["window"],
            "matches": [
                {"attribute": a, "neuron": names[n], "index": int(n), "distance": dist[n, m], "sign": int(sign[n, m])}
                for m, (a, n) in enumerate(zip(attrs, best))
            ],
        }
    )


def nearest(store: Store, attribute: int, top: int) -> tuple[np.ndarray, np.ndarray]:
    """Policy Dissection's ``top`` neurons for one attribute, nearest spectrum first, and their signs."""
    group = store.group("dissect")
    dist = group["distance"][:, attribute]
    order = np.argsort(dist, kind="stable")[:top]
    return order, group["sign"][:, attribute][order].astype(np.int64)
