"""Neuron naming: hidden units after their activation, named ``L:i`` and flat-indexed layer by layer.

Layer ``L`` counts hidden layers from 0 (the first hidden layer of the actor); ``i`` is the unit's index
within the layer. The flat index of ``L:i`` is ``sum(layer_sizes[:L]) + i``.
"""

from __future__ import annotations

from collections.abc import Sequence

from xneuron_cli.errors import XNeuronError, setting


def neuron_names(layer_sizes: Sequence[int]) -> list[str]:
    """All neuron names in flat-index order."""
    return [f"{layer}:{i}" for layer, size in enumerate(layer_sizes) for i in range(size)]


def flat_index(name: str, layer_sizes: Sequence[int]) -> int:
    """The flat index of neuron ``L:i``; a one-line error if the name is malformed or out of range."""
    try:
        layer_text, unit_text = name.split(":")
        layer, unit = int(layer_text), int(unit_text)
    except ValueError:
        raise XNeuronError(f"neuron {name!r} is not of the form L:i (layer:index), e.g. 0:17") from None
    if not 0 <= layer < len(layer_sizes) or not 0 <= unit < layer_sizes[layer]:
        shape = ", ".join(f"layer {k}: 0..{s - 1}" for k, s in enumerate(layer_sizes))
        raise XNeuronError(f"neuron {name!r} does not exist; this policy has {shape}")
    return sum(layer_sizes[:layer]) + unit


def layer_slice(layer_sizes: Sequence[int], layer: int) -> slice:
    """Layer ``layer``'s flat indices."""
    lo = sum(layer_sizes[:layer])
    return slice(lo, lo + layer_sizes[layer])


def chosen_layers(layers: Sequence[int] | None, layer_sizes: Sequence[int], field: str = "layers") -> list[int]:
    """The layers a step asks for (None: each), with a one-line error naming ``field`` for one the policy lacks."""
    chosen = list(range(len(layer_sizes))) if layers is None else list(layers)
    bad = [layer for layer in chosen if not 0 <= layer < len(layer_sizes)]
    if bad:
        raise XNeuronError(f"{setting(field)}: the policy has no layer {bad[0]} (its layers are 0..{len(layer_sizes) - 1})")
    return chosen
