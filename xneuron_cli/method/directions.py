"""The units a store's intervention works on (``records.UNIT_STEPS``): its neurons (basis directions, the paper's), the
features of a sparse autoencoder (``features``: learned directions), or the ``directions`` step's steering vectors or
random directions.
A unit is a direction ``v`` (N,) in the policy's activations, zero outside one layer. Intervening on it adds ``i v``
for one step, and an edit of ``e`` adds ``e v``. That is the policy's offset vector, so the branching engine,
commands and play are the same for every kind of unit (docs/method.md, "Units").

- A **steering vector** for a target (contrastive activation addition: Turner et al. 2023, Rimsky et al. 2024) is,
  in each layer, the mean activation over the recorded steps where the target's attributes run highest minus the
  mean where they run lowest, divided by the rollout's mean |activation| ``a`` (so that the default ``i = 10 a``
  adds ten of those contrasts). A step's score is ``sum_m t_m (A_m - mean_m) / std_m``, ``t`` the target's delta;
  the highest and lowest ``share`` of the steps are compared.
- A **random direction** is uniform on the sphere of the asked ``norm`` within one layer: the control for every
  other kind of direction, as random neurons are for X-neurons.
"""

from __future__ import annotations

import numpy as np

from xneuron_cli.config import DirectionsConfig, Target
from xneuron_cli.errors import XNeuronError
from xneuron_cli.method.effects import target_vector
from xneuron_cli.neurons import chosen_layers, flat_index, layer_slice
from xneuron_cli.sim.units import Runtime
from xneuron_cli.store import Store
from xneuron_cli.store.records import DIRECTIONS, ROLLOUT, UNIT_STEPS, DirectionsInfo, RolloutInfo
from xneuron_cli.store.steps import Step, new_or_cached, run_step

def units_of(store: Store) -> str:
    """The kind of unit the store's intervention worked on: ``"neurons"`` where it has none, or none yet."""
    step = store.units_step()
    return next(kind for kind, holder in UNIT_STEPS.items() if holder == step)


def unit_names(store: Store) -> list[str]:
    """The names of the store's units, in the order of the intervention's unit axis: ``L:i``, ``fL:k``, ``sL:target``
    or ``rL:j``."""
    step = store.units_step()
    return list(store.group(step).attrs["unit_names"]) if step else RolloutInfo.read(store).neuron_names


def unit_directions(store: Store) -> np.ndarray | None:
    """The units' directions (K, N) float32; None for neurons (the identity, never built)."""
    step = store.units_step()
    return store.read(step, "directions") if step else None


def unit_lengths(store: Store) -> np.ndarray:
    """Each unit's length ``|v|`` (K,) float64, in the order of :func:`unit_names`: 1 for a neuron. An edit of ``e``
    moves the activations by ``|e| |v|``, which compares edits of any kind of unit."""
    directions = unit_directions(store)
    if directions is None:
        return np.ones(len(RolloutInfo.read(store).neuron_names))
    return np.linalg.norm(directions.astype(np.float64), axis=1)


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
    """The index of unit ``name`` on the store's unit axis (a neuron ``L:i``, or one of the store's other units
    where it intervened on them); a one-line error for a unit it does not have."""
    kind = units_of(store)
    if kind == "neurons":
        return flat_index(name, RolloutInfo.read(store).layer_sizes)
    names = unit_names(store)
    if name not in names:
        shown = ", ".join(names[:6]) + (", ..." if len(names) > 6 else "")
        raise XNeuronError(f"{name!r} is not one of this store's {len(names)} units ({shown}): it intervened on {kind}")
    return names.index(name)


# -- steering vectors and random directions ----------------------------------------------------------------


def steering_direction(activations: np.ndarray, attributes: np.ndarray, target: np.ndarray, share: float) -> np.ndarray:
    """The mean of ``activations`` (B, D) over the steps whose standardised ``attributes`` (B, M) score highest along
    ``target`` (M,), minus the mean over the lowest-scoring ones, each the ``share`` of the B steps."""
    std = attributes.std(axis=0)
    score = ((attributes - attributes.mean(axis=0)) / np.where(std > 0, std, 1.0)) @ target
    order = np.argsort(score, kind="stable")
    count = max(1, int(round(share * len(score))))
    return activations[order[-count:]].mean(axis=0) - activations[order[:count]].mean(axis=0)


def random_direction(rng: np.random.Generator, size: int, norm: float) -> np.ndarray:
    """Uniform on the sphere of radius ``norm`` in ``size`` dimensions."""
    v = rng.normal(size=size)
    return v * (norm / np.linalg.norm(v))


def directions(store: Store, config: DirectionsConfig, runtime: Runtime | None = None) -> DirectionsInfo:
    """Steering vectors (one per target and layer) or random directions (``config.count`` per layer) into
    ``store/directions``, as units ``intervene`` can work on (``units="directions"``); returns the record."""
    info = RolloutInfo.read(store)
    sizes = info.layer_sizes
    layers = chosen_layers(config.layers, sizes)
    vectors = {name: target_vector(Target(name=name, delta=delta), info.attribute_names, info.env) for name, delta in config.targets.items()}

    def compute(group, status: str) -> dict:
        acts = store.group(ROLLOUT)["activations"][:].astype(np.float64)
        attrs = store.group(ROLLOUT)["attributes"][:]
        keep = ~(np.isnan(acts).any(axis=-1) | np.isnan(attrs).any(axis=-1))
        acts, attrs = acts[keep], attrs[keep]  # (B, N), (B, M): the recorded steps
        mean_abs, rng = info.mean_abs_activation, np.random.default_rng([config.seed, 0xD1EC7])  # a, as in i = 10 a
        names, rows = [], []
        for layer in layers:
            part_of = layer_slice(sizes, layer)
            if config.kind == "steering":
                made = [(f"s{layer}:{name}", steering_direction(acts[:, part_of], attrs, t, config.share) / mean_abs) for name, t in vectors.items()]
            else:
                made = [(f"r{layer}:{j}", random_direction(rng, sizes[layer], config.norm)) for j in range(config.count)]
            for name, part in made:
                v = np.zeros(acts.shape[1], np.float32)
                v[part_of] = part
                names.append(name)
                rows.append(v)
        d = np.stack(rows)
        store.array(group, "directions", d.shape, d.shape, "float32", np.nan)[...] = d
        return {"unit_names": names, "norms": [float(np.linalg.norm(v.astype(np.float64))) for v in d]}

    ran = run_step(store, Step(DIRECTIONS, config.model_dump(), compute), (runtime or Runtime()).force)
    return DirectionsInfo.read(store).as_ran(new_or_cached(ran))
