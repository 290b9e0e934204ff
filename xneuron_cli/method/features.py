"""``features``: a sparse autoencoder per layer, trained on the rollout's recorded activations, whose features become
units that ``intervene`` can work on instead of neurons (docs/method.md, "Units").

The paper edits single neurons and names their polysemanticity as its limit. A sparse autoencoder (dictionary
learning; the top-k form of Gao et al. 2024) rewrites a layer's activation ``x`` (D,) as a sparse sum of F > D
learned directions:

    z = TopK(ReLU((x - b_dec) W_enc + b_enc)),   x_hat = z W_dec + b_dec,   each row of W_dec of unit norm,

trained by Adam on the squared error ``||x - x_hat||^2`` (seeded, one torch thread: the same seed gives the same
dictionary bit for bit on one machine). Reported per layer: the explained variance ``1 - sum ||x - x_hat||^2 /
sum ||x - mean x||^2``, the mean L0 (features active per step) and the dead features (never active on the data).

Feature k of layer L is the unit ``fL:k``: the direction ``W_dec[k]`` scaled by ``a_k / a``, where ``a_k`` is the
feature's mean activation where it is active and ``a`` the rollout's mean |activation| over all neurons. An
intervention of ``i`` (by default 10 x ``a``) on the unit then adds ten of the feature's typical activations along
its direction, as ``i`` on a neuron adds ten of the mean |activation|. Dead features are not units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from xneuron_cli.config import FeaturesConfig
from xneuron_cli.errors import XNeuronError, setting
from xneuron_cli.neurons import chosen_layers, layer_slice
from xneuron_cli.sim.units import Runtime
from xneuron_cli.store import Store
from xneuron_cli.store.records import FEATURES, ROLLOUT, FeaturesInfo, RolloutInfo
from xneuron_cli.store.steps import Step, new_or_cached, run_step


@dataclass(frozen=True)
class SAE:
    """A trained top-k sparse autoencoder of one layer (float32 arrays)."""

    encoder: np.ndarray  # (D, F)
    encoder_bias: np.ndarray  # (F,)
    decoder: np.ndarray  # (F, D), unit rows
    decoder_bias: np.ndarray  # (D,)
    k: int

    def encode(self, x: np.ndarray) -> np.ndarray:
        """``z`` (B, F): the k largest positive pre-activations of each row, the others 0."""
        with torch.no_grad():
            return _encode(torch.as_tensor(np.asarray(x, np.float32)), *map(torch.as_tensor, (self.encoder, self.encoder_bias, self.decoder_bias)), self.k).numpy()

    def decode(self, z: np.ndarray) -> np.ndarray:
        return np.asarray(z, np.float32) @ self.decoder + self.decoder_bias


def _encode(x: torch.Tensor, w_enc: torch.Tensor, b_enc: torch.Tensor, b_dec: torch.Tensor, k: int) -> torch.Tensor:
    pre = torch.relu((x - b_dec) @ w_enc + b_enc)
    values, index = pre.topk(k, dim=1)
    return torch.zeros_like(pre).scatter(1, index, values)


def train_sae(x: np.ndarray, width: int, k: int, epochs: int, batch: int = 256, lr: float = 1e-3, seed: int = 0) -> SAE:
    """Train a top-k SAE of ``width`` features on the rows of ``x`` (B, D). The decoder starts as random unit rows and
    the encoder as its transpose (Gao et al.), the decoder bias at the data mean; after each Adam step the decoder's
    rows are put back on the unit sphere."""
    if not 0 < k <= width:
        raise XNeuronError(f"{setting('k', k)} must be between 1 and the dictionary's {width} features")
    data = torch.as_tensor(np.asarray(x, np.float32))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread: the same seed gives the same dictionary bit for bit
    try:
        gen = torch.Generator().manual_seed(seed)
        decoder = torch.randn(width, data.shape[1], generator=gen)
        decoder /= decoder.norm(dim=1, keepdim=True)
        w_dec = torch.nn.Parameter(decoder)
        w_enc = torch.nn.Parameter(decoder.T.clone())
        b_enc = torch.nn.Parameter(torch.zeros(width))
        b_dec = torch.nn.Parameter(data.mean(dim=0))
        optimiser = torch.optim.Adam([w_enc, b_enc, w_dec, b_dec], lr=lr)
        for _ in range(epochs):
            order = torch.randperm(len(data), generator=gen)
            for start in range(0, len(data), batch):
                rows = data[order[start : start + batch]]
                loss = ((_encode(rows, w_enc, b_enc, b_dec, k) @ w_dec + b_dec - rows) ** 2).sum(dim=1).mean()
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
                with torch.no_grad():
                    w_dec /= w_dec.norm(dim=1, keepdim=True)
    finally:
        torch.set_num_threads(threads)
    detach = lambda t: t.detach().numpy().astype(np.float32)  # noqa: E731
    return SAE(detach(w_enc), detach(b_enc), detach(w_dec), detach(b_dec), k)


def quality(sae: SAE, x: np.ndarray) -> tuple[dict, np.ndarray]:
    """Explained variance, mean L0 and dead features of ``sae`` on the rows of ``x``; and each feature's typical
    activation, its mean where it is active (0 for a dead one). One encoding serves both."""
    z = sae.encode(x)
    residual = ((x - sae.decode(z)) ** 2).sum()
    total = ((x - x.mean(axis=0)) ** 2).sum()
    active = (z > 0).sum(axis=0)
    typical = np.where(active > 0, z.sum(axis=0) / np.maximum(active, 1), 0.0)
    return {"explained_variance": float(1 - residual / total) if total > 0 else float("nan"),
            "mean_l0": float((z > 0).sum(axis=1).mean()), "dead": int((active == 0).sum()), "features": int(z.shape[1])}, typical  # fmt: skip


def layer_rows(activations: np.ndarray, layer_sizes: list[int], layer: int) -> np.ndarray:
    """The recorded steps of one layer as rows (B, D): NaN steps (after an episode ended) left out."""
    rows = activations[..., layer_slice(layer_sizes, layer)].reshape(-1, layer_sizes[layer])
    return rows[~np.isnan(rows).any(axis=1)]


def features(store: Store, config: FeaturesConfig | None = None, runtime: Runtime | None = None) -> FeaturesInfo:
    """Train a sparse autoencoder on each chosen layer's recorded activations into ``store/features``: each layer's
    SAE (``encoder_L`` ...), and the units (``directions`` (K, N), zero outside the unit's layer, and ``typical``);
    returns the record (per-layer quality, the unit names; ``ran`` set)."""
    config = config or FeaturesConfig()
    info = RolloutInfo.read(store)
    layers = chosen_layers(config.layers, info.layer_sizes)

    def compute(group, status: str) -> dict:
        activations = store.group(ROLLOUT)["activations"][:]
        mean_abs = info.mean_abs_activation  # the a of the intervention magnitude i = 10 a
        n, names, directions, typicals, per_layer = activations.shape[-1], [], [], [], {}
        for layer in layers:
            x = layer_rows(activations, info.layer_sizes, layer)
            sae = train_sae(x, config.expansion * info.layer_sizes[layer], config.k, config.epochs, config.batch, config.lr, config.seed)
            for name, values in (("encoder", sae.encoder), ("encoder_bias", sae.encoder_bias), ("decoder", sae.decoder),
                                 ("decoder_bias", sae.decoder_bias)):  # fmt: skip
                store.array(group, f"{name}_{layer}", values.shape, values.shape, "float32", np.nan)[...] = values
            per_layer[str(layer)], typical = quality(sae, x)
            for j in np.flatnonzero(typical > 0):
                d = np.zeros(n, np.float32)
                d[layer_slice(info.layer_sizes, layer)] = sae.decoder[j] * np.float32(typical[j] / mean_abs)
                names.append(f"f{layer}:{j}")
                directions.append(d)
                typicals.append(float(typical[j]))
        if not names:
            raise XNeuronError("every feature is dead; train longer, or with a smaller expansion or a larger k")
        d = np.stack(directions)
        store.array(group, "directions", d.shape, d.shape, "float32", np.nan)[...] = d
        store.array(group, "typical", (len(names),), (len(names),), "float64", np.nan)[...] = np.array(typicals)
        return {"unit_names": names, "layers": per_layer, "mean_abs_activation": mean_abs}

    ran = run_step(store, Step(FEATURES, config.model_dump(), compute), (runtime or Runtime()).force)
    return FeaturesInfo.read(store).as_ran(new_or_cached(ran))
