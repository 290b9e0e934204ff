"""The Policy Dissection baseline (the paper's comparison), in two variants.

For every neuron n and attribute m, the short-time Fourier transform of the activation trace h_n and of
the attribute trace a_m of the same rollout episodes; the neuron matched to an attribute is the one whose
magnitude spectrogram is nearest the attribute's, and a phase comparison gives the sign. It is a
correlation analysis: nothing is intervened on.

- xneuron's reading (the default), written from the paper's description: traces standardised per episode
  (the match is about shape in time, not units), a Hann STFT of window 32 and hop 16, not centred, the
  frames of all episodes pooled, the RMS difference of magnitudes, and the sign of the cross spectrum at
  the attribute's dominant frequency.
- ``faithful``: what metadriverse/policydissect itself computes. Raw traces; ``librosa.stft(n_fft=32)``
  (hop 8, centred with zero padding, periodic Hann window); per episode, the Frobenius norm of the
  difference of the two magnitude spectrograms, averaged over episodes; the sign from its phase
  coefficient ``1 - 2 |mean_frames(phase_h - phase_a)| / pi`` at the frequency bin where the magnitudes
  differ most. Where the original matched an observation dimension rather than a kinematic quantity
  (metadrive: the lateral position and the speed), the matching attributes are replaced by that
  observation dimension (``ORIGINAL_OBSERVATIONS``).
"""

from __future__ import annotations

import numpy as np

from xneuron_cli.config import DissectConfig
from xneuron_cli.errors import XNeuronError, setting
from xneuron_cli.sim.units import Runtime
from xneuron_cli.store import Store, to_jsonable
from xneuron_cli.store.records import DISSECT, ROLLOUT, DissectInfo, Matches, RolloutInfo
from xneuron_cli.store.steps import Step, new_or_cached, run_step

#: The original's STFT: librosa.stft(n_fft=32) and librosa's default hop, n_fft // 4.
FAITHFUL_FFT, FAITHFUL_HOP = 32, 8
#: Where the original matched an observation dimension: attribute -> (observation index, sign of the attribute
#: along it). metadrive-like's observation 3 is the distance to the left road edge (turning left lowers it),
#: 0 the speed.
ORIGINAL_OBSERVATIONS = {
    "metadrive-like": {
        "yaw_rate": (3, -1), "heading": (3, -1), "lateral_offset": (3, -1), "steering": (3, -1),
        "speed": (0, 1), "acceleration": (0, 1),
    },
}  # fmt: skip


def centred_stft(trace: np.ndarray, n_fft: int = FAITHFUL_FFT, hop: int = FAITHFUL_HOP) -> np.ndarray:
    """``librosa.stft(trace, n_fft, hop_length=hop)`` of traces ``(T, ...)`` along axis 0: zero-padded by n_fft/2
    at both ends, periodic Hann window; ``(bins, frames, ...)`` as librosa orders them."""
    pad = n_fft // 2
    padded = np.concatenate([np.zeros((pad, *trace.shape[1:])), trace, np.zeros((pad, *trace.shape[1:]))])
    frames = 1 + (len(padded) - n_fft) // hop
    taper = (0.5 - 0.5 * np.cos(2 * np.pi * np.arange(n_fft) / n_fft)).reshape(n_fft, *([1] * (trace.ndim - 1)))
    stacked = np.stack([padded[f * hop : f * hop + n_fft] * taper for f in range(frames)], axis=1)  # (n_fft, F, ...)
    return np.fft.rfft(stacked, axis=0)


def faithful_spectra(activations: np.ndarray, traces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The original's distances (N, J) and signs (N, J) between activations ``(S, T, N)`` and traces ``(S, T, J)``.

    Per episode (over its own length; episodes shorter than the window are left out): the Frobenius norm of
    the magnitude difference, and the phase coefficient at the bin where the magnitudes differ most; both
    averaged over episodes. The sign is that of the mean coefficient.
    """
    lengths = (~np.isnan(traces).any(axis=2)).sum(axis=1)
    used = [s for s in range(len(lengths)) if lengths[s] >= FAITHFUL_FFT]
    if not used:
        raise XNeuronError(f"every episode is shorter than the STFT window {FAITHFUL_FFT}; use longer episodes")
    n, j = activations.shape[2], traces.shape[2]
    dist, relation = np.zeros((n, j)), np.zeros((n, j))
    for s in used:
        h = centred_stft(activations[s, : lengths[s]].astype(np.float64))  # (K, F, N)
        a = centred_stft(traces[s, : lengths[s]].astype(np.float64))  # (K, F, J)
        mag_h, mag_a, ph_h, ph_a = np.abs(h), np.abs(a), np.angle(h), np.angle(a)
        for k in range(j):
            diff = mag_h - mag_a[:, :, k : k + 1]  # (K, F, N)
            dist[:, k] += np.sqrt((diff**2).sum(axis=(0, 1)))
            base = np.argmax(np.sqrt((diff**2).sum(axis=1)), axis=0)  # (N,): the bin whose magnitudes differ most
            phase = (ph_h - ph_a[:, :, k : k + 1]).mean(axis=1)  # (K, N)
            relation[:, k] += 1.0 - 2.0 * np.abs(phase[base, np.arange(n)] / np.pi)
    dist, relation = dist / len(used), relation / len(used)
    return dist, np.where(relation >= 0, 1, -1).astype(np.int8)


def original_traces(env: str, attributes: np.ndarray, observations: np.ndarray, names: list[str]) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The traces the original matches, one per attribute: the attribute, or the observation dimension the
    original used for it (``ORIGINAL_OBSERVATIONS``); the sign of the attribute along each, and what each is."""
    mapping = ORIGINAL_OBSERVATIONS.get(env, {})
    traces, signs, used = attributes.copy(), np.ones(len(names), np.int8), []
    for m, name in enumerate(names):
        if name in mapping:
            index, sign = mapping[name]
            traces[:, :, m], signs[m] = observations[:, :, index], sign
            used.append(f"obs[{index}]")
        else:
            used.append(name)
    return traces, signs, used


def stft(traces: np.ndarray, window: int) -> np.ndarray:
    """Hann-windowed STFT with hop window/2 along axis 0 of ``traces (T, ...)``: ``(frames, window//2+1, ...)``."""
    t = traces.shape[0]
    if t < window:
        raise XNeuronError(f"episodes of {t} steps are shorter than the STFT window {window}; use longer episodes or a smaller {setting('window')}")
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


def dissect(store: Store, config: DissectConfig | None = None, runtime: Runtime | None = None) -> Matches:
    """Match every attribute to its nearest neuron by spectrum into ``store/dissect`` (``faithful``: as the
    original computes it; module docstring). Returns the matches (``ran`` set)."""
    config = config or DissectConfig()
    rollout = store.group(ROLLOUT)
    info = RolloutInfo.of(rollout)
    stored = {"window": FAITHFUL_FFT if config.faithful else config.window, "rollout": info.config}
    stored |= {"faithful": True} if config.faithful else {}

    def compute(group, status: str) -> None:
        if config.faithful:
            names = info.attribute_names
            traces, along, used = original_traces(info.env, rollout["attributes"][:], rollout["observations"][:], names)
            dist, sign = faithful_spectra(rollout["activations"][:], traces)
            sign = (sign * along[None, :]).astype(np.int8)
            arrays = (("distance", dist, "float64"), ("sign", sign, "int8"))
            group.attrs["traces"] = used
        else:
            dist, sign, dominant = spectra(rollout["activations"][:], rollout["attributes"][:], config.window)
            arrays = (("distance", dist, "float64"), ("sign", sign, "int8"), ("dominant_bin", dominant, "int64"))
        for name, values, dtype in arrays:
            store.array(group, name, values.shape, values.shape, dtype, 0)[...] = values

    ran = run_step(store, Step(DISSECT, stored, compute), (runtime or Runtime()).force)
    return matches(store).as_ran(new_or_cached(ran))


def matches(store: Store) -> Matches:
    """For each attribute, its matched neuron (smallest spectral distance) and the sign, as ``dissect --json``."""
    group, info, made = store.group(DISSECT), RolloutInfo.read(store), DissectInfo.read(store)
    names, attrs = info.neuron_names, info.attribute_names
    dist, sign = group["distance"][:], group["sign"][:]
    best = np.argmin(dist, axis=0)
    traces = made.traces or attrs
    rows = [{"attribute": a, "trace": traces[m], "neuron": names[n], "index": int(n), "distance": dist[n, m], "sign": int(sign[n, m])}
            for m, (a, n) in enumerate(zip(attrs, best))]  # fmt: skip
    return Matches(int(made.window), bool(made.faithful), to_jsonable(rows))


def nearest(store: Store, attribute: int, top: int) -> tuple[np.ndarray, np.ndarray]:
    """Policy Dissection's ``top`` neurons for one attribute, nearest spectrum first, and their signs."""
    group = store.group(DISSECT)
    dist = group["distance"][:, attribute]
    order = np.argsort(dist, kind="stable")[:top]
    return order, group["sign"][:, attribute][order].astype(np.int64)
