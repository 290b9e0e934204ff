"""Twin neurons: in a policy that is mirror-equivariant, each neuron has a twin with the mirrored effect.

Why: an actor with ``actor(M_obs o) = M_act actor(o)`` (``xneuron train --mirror``) has hidden units in mirror pairs,
so a neuron that turns the walker left has a twin that turns it right. Its ranking need not show the twin: the
rollout's episodes need not visit both mirror images of the gait evenly, and then a turn to one side is measured
on fewer states. Locating a behaviour can then also try the twins of the neurons located for its mirror image
(``locate --twins``). The pairs are found from the policy itself, not taken on trust from a file's note: the units
whose activations on the mirrored observations are each other's, on the rollout's own observations.
"""

from __future__ import annotations

from itertools import zip_longest

import numpy as np

from xneuron_cli.config import Target
from xneuron_cli.errors import XNeuronError, setting
from xneuron_cli.policies.base import Policy
from xneuron_cli.sim.pair import open_from_store
from xneuron_cli.store import Store
from xneuron_cli.store.records import ROLLOUT, RolloutInfo

#: How far (in activation) a unit and its twin may differ on mirrored inputs: float32 rounding of a tanh MLP.
TOLERANCE = 1e-4


def find_twins(policy: Policy, observations: np.ndarray, mirror: tuple) -> np.ndarray | None:
    """``twin[n]``, the unit whose activation on every mirrored observation is unit ``n``'s on the observation, or
    None if not every unit has one (a policy that is not mirror-equivariant)."""
    obs = np.asarray(observations, np.float32)
    obs = obs[np.isfinite(obs).all(axis=1)]
    if not len(obs):
        return None
    index, sign = np.asarray(mirror[0]), np.asarray(mirror[1], np.float32)
    _, seen = policy.act(obs)
    _, mirrored = policy.act(sign * obs[:, index])
    twin = np.full(seen.shape[1], -1)
    for n in range(seen.shape[1]):
        gap = np.abs(mirrored - seen[:, [n]]).max(axis=0)
        m = int(np.argmin(gap))
        if gap[m] > TOLERANCE:
            return None
        twin[n] = m
    return twin if np.array_equal(twin[twin], np.arange(len(twin))) else None


def store_twins(store: Store, policy: Policy, mirror: tuple | None) -> np.ndarray:
    """The twins of the store's policy, found on (up to 256 of) its rollout's observations; refused in one line
    where the env declares no mirror or the policy has no twins."""
    info = RolloutInfo.read(store)
    if mirror is None:
        raise XNeuronError(f"{info.env} declares no mirror symmetry (observation_mirror), so its neurons have no twins; "
                           f"drop {setting('twins')}")  # fmt: skip
    obs = store.read(ROLLOUT, "observations")
    twin = find_twins(policy, obs.reshape(-1, obs.shape[-1])[:256], mirror)
    if twin is None:
        raise XNeuronError(f"{info.policy} is not mirror-equivariant (no unit pairs with another on mirrored "
                           f"observations), so its neurons have no twins; drop {setting('twins')}, or train it with {setting('mirror', True)}")  # fmt: skip
    return twin


def mirrored_target(target: Target, attribute_names: list[str], mirror: tuple | None) -> Target:
    """The target's mirror image (a left turn for a right one): each attribute's change moved to its mirror
    attribute with the mirror's sign; refused in one line where the env does not know how its attributes mirror."""
    if mirror is None:
        raise XNeuronError(f"the env does not say how its attributes mirror, so {target.name} has no mirror image; drop {setting('twins')}")
    delta = {}
    for name, value in target.delta.items():
        if name not in attribute_names:
            raise XNeuronError(f"target {target.name} names unknown attribute {name!r}")
        m = attribute_names.index(name)
        image = int(np.flatnonzero(np.asarray(mirror[0]) == m)[0])  # apply(mirror, d)[image] = sign * d[m]
        delta[attribute_names[image]] = float(mirror[1][image]) * value
    return target.model_copy(update={"name": f"{target.name}.mirrored", "delta": delta, "success": None})


def twins_and_image(store: Store, target: Target) -> tuple[np.ndarray, Target]:
    """The store's twin of each neuron and the target's mirror image, from its env and policy."""
    env, policy = open_from_store(store)
    try:
        return store_twins(store, policy, env.observation_mirror), mirrored_target(target, env.attribute_names, env.attribute_mirror)
    finally:
        env.close()


def alternate(own: list[tuple[int, int]], image: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """(neuron, sign) pairs alternating between ``own`` (the target's ranking) and ``image`` (the twins of its mirror
    image's, with their partners' signs), each neuron once, at its first place."""
    picks: dict[int, int] = {}
    for pair in zip_longest(own, image):
        for entry in pair:
            if entry is not None and entry[0] not in picks:
                picks[entry[0]] = entry[1]
    return list(picks.items())
