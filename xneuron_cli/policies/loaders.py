"""Loaders that turn a policy file into a hooked :class:`Policy`, one function per format."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import torch
from torch import nn

from xneuron_cli.errors import XNeuronError
from xneuron_cli.policies.base import (
    ACTIVATION_TYPES,
    Policy,
    clip_to_bounds,
    file_fingerprint,
    hidden_activations,
    squash_to_bounds,
)


def load_sb3(path: Path, low: np.ndarray, high: np.ndarray) -> Policy:
    """A stable-baselines3 ``.zip`` (PPO, A2C, SAC, TD3 with MLP actors), deterministic action.

    The policy class is rebuilt from the zip itself, so any algorithm that saves one of these policy classes
    loads the same way, and ``_predict`` is SB3's own deterministic action path.
    """
    from stable_baselines3.common.save_util import load_from_zip_file

    try:
        data, params, _ = load_from_zip_file(str(path), device="cpu", print_system_info=False)
    except (zipfile.BadZipFile, KeyError, ValueError, RuntimeError) as exc:
        raise XNeuronError(f"{path} is not a readable stable-baselines3 .zip ({exc}); save it with model.save()") from None
    policy_cls = data.get("policy_class")
    if not isinstance(policy_cls, type) or "policy" not in (params or {}):
        raise XNeuronError(f"{path} holds no stable-baselines3 policy; save it with model.save()")
    sb3 = policy_cls(
        observation_space=data["observation_space"],
        action_space=data["action_space"],
        lr_schedule=lambda _: 0.0,
        **data.get("policy_kwargs", {}),
    )
    _load_actor_weights(sb3, params["policy"], path)
    sb3.set_training_mode(False)
    modules = _sb3_actor_modules(sb3, path)
    space = data["action_space"]
    post = squash_to_bounds(space.low, space.high) if sb3.squash_output else clip_to_bounds(space.low, space.high)
    if np.shape(low) != space.shape:
        raise XNeuronError(f"{path} acts in {space.shape[0]} dimensions but the env has {np.size(low)}; use the env it was trained on")
    return Policy(
        hidden_activations(modules),
        forward=lambda x: sb3._predict(x, deterministic=True),
        postprocess=post,
        obs_size=int(np.prod(data["observation_space"].shape)),
        act_size=int(space.shape[0]),
        kind=f"sb3:{policy_cls.__name__}",
        source=str(path),
        fingerprint=file_fingerprint(path),
        linears=_linears(modules),
    )


def _linears(modules: list[nn.Module]) -> list[nn.Module]:
    return [m for m in modules if isinstance(m, nn.Linear)]


#: State-dict keys the deterministic actor never reads; an actor-only zip (``xneuron train``) omits them.
_NOT_ACTOR = ("critic.", "critic_target.", "value_net.", "mlp_extractor.value_net.", "log_std")


def _load_actor_weights(sb3: nn.Module, state: dict, path: Path) -> None:
    """Load a full SB3 state dict, or an actor-only one: missing critic/value weights are fine, actor ones not."""
    result = sb3.load_state_dict(state, strict=False)
    missing = [k for k in result.missing_keys if not k.startswith(_NOT_ACTOR)]
    if missing or result.unexpected_keys:
        bad = (missing or result.unexpected_keys)[0]
        raise XNeuronError(f"{path}: its weights do not fit its own policy class ({bad!r}); save it again with model.save()")


def _sb3_actor_modules(sb3: nn.Module, path: Path) -> list[nn.Module]:
    """The actor's layers in order: PPO/A2C's policy_net, SAC's latent_pi + mu, TD3's mu."""
    if hasattr(sb3, "mlp_extractor"):
        return [*sb3.mlp_extractor.policy_net, sb3.action_net]
    actor = getattr(sb3, "actor", None)
    if actor is not None and hasattr(actor, "latent_pi"):
        return [*actor.latent_pi, actor.mu]
    if actor is not None and isinstance(getattr(actor, "mu", None), nn.Sequential):
        return list(actor.mu)
    raise XNeuronError(f"{path}: {type(sb3).__name__} is not an MLP actor xneuron knows (PPO, A2C, SAC, TD3)")


def load_rllib_npz(path: Path, low: np.ndarray, high: np.ndarray) -> Policy:
    """The RLlib SAC actor ``.npz`` of Policy Dissection: tanh hidden layers, (mean, log std) head, tanh(mean)."""
    try:
        arrays = dict(np.load(path))
    except (OSError, ValueError) as exc:
        raise XNeuronError(f"{path} is not a readable .npz ({exc})") from None
    hidden = sorted(k[: -len(".kernel")] for k in arrays if k.endswith(".kernel") and k != "action_out.kernel")
    if "action_out.kernel" not in arrays or not hidden:
        raise XNeuronError(f"{path} lacks action_<k>.kernel / action_out.kernel arrays; see docs/policies.md for the format")
    layers: list[nn.Module] = []
    for name in [*hidden, "action_out"]:
        kernel, bias = arrays[f"{name}.kernel"], arrays[f"{name}.bias"]
        linear = nn.Linear(*kernel.shape)
        with torch.no_grad():
            linear.weight.copy_(torch.as_tensor(kernel.T))
            linear.bias.copy_(torch.as_tensor(bias))
        layers += [linear, nn.Tanh()] if name != "action_out" else [linear]
    net = nn.Sequential(*layers).eval()
    act_size = arrays["action_out.bias"].shape[0] // 2
    if np.size(low) != act_size:
        raise XNeuronError(f"{path} acts in {act_size} dimensions but the env has {np.size(low)}; use the env it was trained on")
    return Policy(
        hidden_activations(list(net)),
        forward=lambda x: torch.tanh(net(x)[:, :act_size]),
        postprocess=squash_to_bounds(low, high),
        obs_size=int(arrays[f"{hidden[0]}.kernel"].shape[0]),
        act_size=act_size,
        kind="rllib-npz",
        source=str(path),
        fingerprint=file_fingerprint(path),
        linears=_linears(list(net)),
    )


def load_torchscript(path: Path, low: np.ndarray, high: np.ndarray) -> Policy:
    """A TorchScript MLP (Linear and activation layers in order) mapping observations to actions.

    Loaded script modules refuse forward hooks, so the same weights are rebuilt as an eager ``nn.Sequential``
    and checked against the script on random inputs; the output is clipped to the action bounds.
    """
    try:
        script = torch.jit.load(str(path), map_location="cpu").eval()
    except (RuntimeError, ValueError) as exc:
        raise XNeuronError(f"{path} is not a TorchScript file ({str(exc).splitlines()[0]})") from None
    eager = {cls.__name__: cls for cls in (nn.Linear, *ACTIVATION_TYPES)}
    layers: list[nn.Module] = []
    for _, module in script.named_modules():
        kind = getattr(module, "original_name", "")
        if kind == "Linear":
            linear = nn.Linear(module.weight.shape[1], module.weight.shape[0], bias=module.bias is not None)
            linear.load_state_dict(module.state_dict())
            layers.append(linear)
        elif kind in eager and kind != "Linear":
            layers.append(eager[kind]())
    net = nn.Sequential(*layers).eval()
    if not layers or not isinstance(layers[0], nn.Linear):
        raise XNeuronError(f"{path} is not a plain MLP of Linear and activation layers; xneuron cannot hook it")
    obs_size = layers[0].in_features
    probe = torch.randn(8, obs_size, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        same = torch.allclose(script(probe), net(probe), atol=1e-5)
    if not same:
        raise XNeuronError(f"{path} is not a plain MLP of Linear and activation layers in order; xneuron cannot hook it")
    act_size = next(m for m in reversed(layers) if isinstance(m, nn.Linear)).out_features
    if np.size(low) != act_size:
        raise XNeuronError(f"{path} acts in {act_size} dimensions but the env has {np.size(low)}; use the env it was trained on")
    return Policy(
        hidden_activations(layers),
        forward=net,
        postprocess=clip_to_bounds(low, high),
        obs_size=obs_size,
        act_size=act_size,
        kind="torchscript",
        source=str(path),
        fingerprint=file_fingerprint(path),
        linears=_linears(layers),
    )
