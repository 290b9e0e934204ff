"""The units a store's intervention works on: its neurons (basis directions, the paper's), or the features of a sparse
autoencoder (``features``: learned directions, one layer each). A unit is a direction ``v`` (N,) in the policy's
activations, zero outside its layer; intervening on it adds ``i v`` for one step, and an edit of ``e`` adds ``e v``
(the policy's offset vector, so the branching engine, commands and play are the same for every kind of unit).
docs/method.md, "Units".
"""

from __future__ import annotations

import numpy as np

from xneuron_cli.errors import XNeuronError
from xneuron_cli.neurons import flat_index
from xneuron_cli.store import Store
from xneuron_cli.store.records import FEATURES, INTERVENE, ROLLOUT, FeaturesInfo, RolloutInfo

#: What ``InterveneConfig.units`` may name.
UNITS = ("neurons", "features")


def units_of(store: Store) -> str:
    """The kind of unit the store's intervention worked on: ``"neurons"`` where it has none, or none yet."""
    return store.root[INTERVENE].attrs["config"].get("units", "neurons") if INTERVENE in store.root else "neurons"


def unit_names(store: Store) -> list[str]:
    """The names of the store's units, in the order of the intervention's unit axis: ``L:i`` or ``fL:k``."""
    if units_of(store) == "features":
        return FeaturesInfo.read(store).unit_names
    return RolloutInfo.read(store).neuron_names


def unit_directions(store: Store) -> np.ndarray | None:
    """The units' directions (K, N) float32; None for neurons (the identity, never built)."""
    return store.read(FEATURES, "directions") if units_of(store) == "features" else None


def unit_direction(store: Store, index: int) -> np.ndarray:
    """Unit ``index``'s direction (N,), float64: a one-hot vector for a neuron."""
    directions = unit_directions(store)
    if directions is None:
        d = np.zeros(len(RolloutInfo.read(store).neuron_names))
        d[index] = 1.0
        return d
    return directions[index].astype(np.float64)


def unit_activations(store: Store, index: int) -> np.ndarray:
    """The rollout's activations along unit ``index``, in the unit's own scale (``h . v / |v|^2``; a neuron's own
    activations), so that its edit bound is set as a neuron's is (``search.bound_of``)."""
    activations = store.read(ROLLOUT, "activations")
    directions = unit_directions(store)
    if directions is None:
        return activations[:, :, index]
    v = directions[index].astype(np.float64)
    return activations.astype(np.float64) @ v / float(v @ v)


def unit_index(store: Store, name: str) -> int:
    """The index of unit ``name`` on the store's unit axis (a neuron ``L:i``, or a feature ``fL:k`` where the store
    intervened on features); a one-line error for a unit it does not have."""
    if units_of(store) == "neurons":
        return flat_index(name, RolloutInfo.read(store).layer_sizes)
    names = unit_names(store)
    if name not in names:
        shown = ", ".join(names[:6]) + (", ..." if len(names) > 6 else "")
        raise XNeuronError(f"{name!r} is not one of this store's {len(names)} feature units ({shown}): it intervened on features")
    return names.index(name)
