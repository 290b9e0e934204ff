"""A mirror-equivariant SAC actor and a replay buffer that stores every transition twice, as seen and mirrored.

Why: a walk-forward policy trained as usual may learn to turn one way only (the body-frame Ant's neurons turn it
left, none right: docs/results-notes.md). If the body has a mirror symmetry ``M_obs``/``M_act`` (an env's
``observation_mirror``/``action_mirror``, signed permutations), an actor with ``actor(M_obs x) = M_act actor(x)``
has hidden units in mirror pairs: unit ``i`` and unit ``i + H/2`` of each layer swap when the observation is
mirrored. Every neuron then has a twin whose edit has the mirrored effect, so a neuron that turns left has one that
turns right, by construction.

How: each actor ``Linear`` is parametrised by an unconstrained weight ``V`` projected onto the equivariant ones,
``W = (V + P_out V P_in) / 2`` (and ``b = (c + P_out c) / 2``), where ``P`` are the layer's input and output
mirrors; the projection is onto the subspace ``P_out W P_in = W``, since each ``P`` is a symmetric involution.
The critics are plain MLPs; the replay buffer adds the mirrored copy of each transition (same reward and done: the
reward is mirror-invariant), so they learn a mirror-invariant Q (symmetry by data, Yu, Turk and Liu 2018).
The bundled actor is saved with its projected weights as an ordinary SB3 ``MlpPolicy`` actor, so every loader
reads it as a plain MLP.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.sac.policies import Actor, SACPolicy
from torch import nn
from torch.nn.utils import parametrize

#: (indices, signs): entry i of the mirrored vector is ``signs[i] * x[indices[i]]``.
Mirror = tuple[tuple[int, ...], tuple[float, ...]]


def check_mirror(mirror: Mirror, size: int) -> None:
    """A signed permutation that is its own inverse (a reflection), of the given size."""
    index, sign = np.asarray(mirror[0]), np.asarray(mirror[1])
    if index.shape != (size,) or sorted(index.tolist()) != list(range(size)):
        raise ValueError(f"a mirror of {size} entries needs a permutation of 0..{size - 1}")
    if not (np.all(index[index] == np.arange(size)) and np.all(sign * sign[index] == 1)):
        raise ValueError("a mirror must be its own inverse (a reflection)")


def hidden_mirror(width: int) -> Mirror:
    """Units ``i`` and ``i + width/2`` swap: the hidden layers' mirror."""
    if width % 2:
        raise ValueError(f"a mirror-equivariant layer needs an even width, not {width}")
    half = width // 2
    return tuple([*range(half, width), *range(half)]), (1.0,) * width


def apply(mirror: Mirror, x: np.ndarray) -> np.ndarray:
    """The mirrored copy of ``x`` along its last axis."""
    return np.asarray(mirror[1], dtype=x.dtype) * x[..., list(mirror[0])]


def unsigned(mirror: Mirror) -> Mirror:
    """The permutation without signs (what a log standard deviation, a magnitude, transforms by)."""
    return mirror[0], (1.0,) * len(mirror[0])


def project(value, out_index, out_sign, in_index=None, in_sign=None):
    """``(V + P_out V P_in) / 2`` for a weight (``out x in``), ``(c + P_out c) / 2`` for a bias: the nearest
    equivariant parameter. Works on numpy arrays and torch tensors alike (indices and signs of the same kind)."""
    if value.ndim == 1:  # a bias: (P_out c)_i = s_i c_{p(i)}
        return (value + out_sign * value[out_index]) / 2
    # (P_out V P_in)_ij = s_out_i V_{p_out(i), p_in(j)} s_in_j
    return (value + (out_sign[:, None] * value[out_index])[:, in_index] * in_sign) / 2


class _Equivariant(nn.Module):
    """Projects a weight (``out x in``) or bias (``out``) onto those that commute with the two mirrors."""

    def __init__(self, out_mirror: Mirror, in_mirror: Mirror | None) -> None:
        super().__init__()
        self.register_buffer("out_index", torch.tensor(out_mirror[0]), persistent=False)
        self.register_buffer("out_sign", torch.tensor(out_mirror[1]), persistent=False)
        mirror = in_mirror or ((), ())
        self.register_buffer("in_index", torch.tensor(mirror[0], dtype=torch.long), persistent=False)
        self.register_buffer("in_sign", torch.tensor(mirror[1]), persistent=False)

    def forward(self, value: torch.Tensor) -> torch.Tensor:
        return project(value, self.out_index, self.out_sign.to(value.dtype), self.in_index,
                       self.in_sign.to(value.dtype))  # fmt: skip


def make_equivariant(layer: nn.Linear, out_mirror: Mirror, in_mirror: Mirror) -> None:
    """Constrain ``layer`` (in place) so that ``layer(P_in x) = P_out layer(x)``."""
    parametrize.register_parametrization(layer, "weight", _Equivariant(out_mirror, in_mirror))
    parametrize.register_parametrization(layer, "bias", _Equivariant(out_mirror, None))


def equivariant_actor(actor: Actor, observation_mirror: Mirror, action_mirror: Mirror) -> Actor:
    """An SB3 SAC actor (MLP ``latent_pi``, ``mu`` and ``log_std`` heads) made mirror-equivariant in place."""
    linears = [m for m in actor.latent_pi if isinstance(m, nn.Linear)]
    previous = observation_mirror
    for layer in linears:
        mirror = hidden_mirror(layer.out_features)
        make_equivariant(layer, mirror, previous)
        previous = mirror
    make_equivariant(actor.mu, action_mirror, previous)
    make_equivariant(actor.log_std, unsigned(action_mirror), previous)
    return actor


class MirrorSACPolicy(SACPolicy):
    """SB3's SAC policy whose actor is mirror-equivariant (module docstring); the critics are unchanged."""

    def __init__(self, *args: Any, observation_mirror: Mirror, action_mirror: Mirror, **kwargs: Any) -> None:
        self.observation_mirror, self.action_mirror = observation_mirror, action_mirror
        super().__init__(*args, **kwargs)

    def make_actor(self, features_extractor: Any = None) -> Actor:
        return equivariant_actor(super().make_actor(features_extractor), self.observation_mirror, self.action_mirror)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "observation_mirror": self.observation_mirror, "action_mirror": self.action_mirror}


class MirrorReplayBuffer(ReplayBuffer):
    """A replay buffer that stores each transition and its mirror image (the reward and done of the seen one)."""

    def __init__(self, *args: Any, observation_mirror: Mirror, action_mirror: Mirror, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.observation_mirror, self.action_mirror = observation_mirror, action_mirror

    def add(self, obs: np.ndarray, next_obs: np.ndarray, action: np.ndarray, reward: np.ndarray, done: np.ndarray,
            infos: list[dict[str, Any]]) -> None:  # fmt: skip
        super().add(obs, next_obs, action, reward, done, infos)
        o, a = self.observation_mirror, self.action_mirror
        super().add(apply(o, np.asarray(obs)), apply(o, np.asarray(next_obs)), apply(a, np.asarray(action)), reward, done, infos)


def plain_actor_state(policy: nn.Module) -> dict[str, torch.Tensor]:
    """The policy's state dict with every parametrised weight written as the plain tensor it computes, under the
    key an unconstrained layer has (``actor.mu.weight``), so the saved actor is an ordinary MLP."""
    out = {}
    for key, value in policy.state_dict().items():
        if ".parametrizations." not in key:
            out[key] = value
        elif key.endswith(".original"):
            module_path, name = key.split(".parametrizations.")
            name = name.removesuffix(".original")
            module = policy.get_submodule(module_path)
            out[f"{module_path}.{name}"] = getattr(module, name).detach().clone()
    return out
