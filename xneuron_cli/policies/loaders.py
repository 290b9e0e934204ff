"""Loaders that turn a policy file into a hooked :class:`Policy`, one function per format.

Opening a policy must not run its author's code. stable-baselines3's own loader unpickles (cloudpickle)
every serialized field of a zip while reading it, so a crafted ``data`` member runs code on open; so do
TorchScript programs (xneuron runs the script to check its rebuilt copy) and ``torch.save`` pickles. The
default loader of SB3 zips, :func:`load_sb3_safe`, reads only plain JSON and the weights
(``torch.load(weights_only=True)``) and rebuilds the MLP actor from them. Anything it cannot read that way,
and every TorchScript file, needs explicit trust: ``--trust-policy-code`` (or ``XNEURON_TRUST_POLICY_CODE=1``),
which switches to SB3's own loader.
"""

from __future__ import annotations

import io
import json
import re
import zipfile
from pathlib import Path

import numpy as np
import torch
from torch import nn

from xneuron_cli.errors import XNeuronError, setting
from xneuron_cli.policies.trust import _TRUST, TRUST_ENV, trusted, trusting, untrusted  # noqa: F401
from xneuron_cli.policies.base import (
    ACTIVATION_TYPES,
    Policy,
    clip_to_bounds,
    file_fingerprint,
    hidden_activations,
    linears_of,
    sb3_actor_modules,
    squash_to_bounds,
)


#: SB3 policy classes whose MLP actor :func:`load_sb3_safe` rebuilds, with their actor's default activation.
SAFE_SB3 = {"ActorCriticPolicy": ("ppo", nn.Tanh), "SACPolicy": ("sac", nn.ReLU), "TD3Policy": ("td3", nn.ReLU),
            "TQCPolicy": ("sac", nn.ReLU)}  # sb3-contrib's TQC: SAC's actor, quantile critics (not needed to act)
_ACTIVATIONS = {cls.__name__: cls for cls in ACTIVATION_TYPES}


def load_sb3_safe(path: Path, low: np.ndarray, high: np.ndarray, activation: str | None = None) -> Policy:
    """A stable-baselines3 ``.zip`` (PPO, A2C, SAC, TD3 with MLP actors) read without unpickling anything.

    From the zip's plain JSON: the policy class's name (from the readable text SB3 writes beside each
    serialized value), the activation (``policy_kwargs.activation_fn``'s text, the class's default if
    absent, or ``activation``), the spaces' shapes and bounds; from ``policy.pth`` (``weights_only``) the
    layer sizes and weights. The actor is rebuilt as the same sequence of Linear and activation layers SB3
    runs, so the actions are SB3's own deterministic ones, bit for bit (tests/test_policies.py).
    """
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
            state = torch.load(io.BytesIO(archive.read("policy.pth")), map_location="cpu", weights_only=True)
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise XNeuronError(f"{path} is not a readable stable-baselines3 .zip ({exc}); save it with model.save()") from None
    except Exception as exc:  # noqa: BLE001 -- torch's weights-only unpickler refuses anything but tensors, in many ways
        raise untrusted(path, f"its weights are not plain tensors ({str(exc).splitlines()[0][:80]})") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise untrusted(path, "its weights are not a plain dict of tensors")
    for key in ("policy_class", "policy_kwargs", "observation_space", "action_space"):
        called = foreign_globals(data.get(key))
        if called:
            raise untrusted(path, f"its {key} field would call {called[0]}, which is no part of an SB3 policy")
    text = str(data.get("policy_class", {}).get("__init__", ""))
    name = re.search(r"<function (\w+)\.__init__", text)
    if name is None or name.group(1) not in SAFE_SB3:
        found = name.group(1) if name else "an unreadable policy class"
        raise untrusted(path, f"{found} is not a policy class xneuron rebuilds without its code ({', '.join(SAFE_SB3)})")
    family, default = SAFE_SB3[name.group(1)]
    kwargs = {k: v for k, v in dict(data.get("policy_kwargs") or {}).items() if not k.startswith(":")}
    unknown = set(kwargs) - {"net_arch", "activation_fn", "log_std_init", "ortho_init", "optimizer_class", "optimizer_kwargs",
                             "use_sde", "squash_output", "share_features_extractor", "n_critics", "normalize_images",
                             "n_quantiles"}  # fmt: skip
    if unknown or kwargs.get("use_sde") or kwargs.get("squash_output") and family == "ppo":
        raise untrusted(path, f"its policy_kwargs ({', '.join(sorted(unknown)) or 'use_sde / squash_output'}) change the network")
    act_cls = _activation_class(path, activation or _class_text(kwargs.get("activation_fn")) or default.__name__)
    obs_size, _ = _space(path, data, "observation_space")
    act_size, (a_low, a_high) = _space(path, data, "action_space")
    if np.size(low) != act_size:
        raise XNeuronError(f"{path} acts in {act_size} dimensions but the env has {np.size(low)}; use the env it was trained on")
    prefixes = {"ppo": ("mlp_extractor.policy_net.", "action_net."), "sac": ("actor.latent_pi.", "actor.mu."), "td3": ("actor.mu.", None)}
    hidden, head = prefixes[family]
    linears = [_linear(state, f"{hidden}{i}") for i in _indices(state, hidden)]
    if head is not None:
        linears.append(_linear(state, head.rstrip(".")))
    if not linears or linears[0].in_features != obs_size or linears[-1].out_features != act_size:
        raise untrusted(path, "its weights are not the MLP actor its policy class describes")
    layers: list[nn.Module] = []
    for k, linear in enumerate(linears):
        layers.append(linear)
        if k < len(linears) - 1:
            layers.append(act_cls())
    net = nn.Sequential(*layers).eval()
    squash = family in ("sac", "td3")
    forward = (lambda x: torch.tanh(net(x))) if squash else net
    post = squash_to_bounds(a_low, a_high) if squash else clip_to_bounds(a_low, a_high)
    return Policy(
        hidden_activations(layers), forward=forward, postprocess=post, obs_size=obs_size, act_size=act_size,
        kind=f"sb3:{name.group(1)}", source=str(path), file_sha256=file_fingerprint(path), linears=linears_of(layers),
    )  # fmt: skip


def sb3_summary(path: Path) -> dict:
    """What an SB3 zip says of itself in plain text (nothing unpickled): the algorithm (from its policy class's module),
    the policy class, ``net_arch``, the activation, and its spaces' sizes and action bounds."""
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise XNeuronError(f"{path} is not a readable stable-baselines3 .zip ({exc}); save it with model.save()") from None
    text = str((data.get("policy_class") or {}).get("__init__", ""))
    module = re.search(r"<function (\w+)\.__init__", text)
    markers = (("top_quantiles_to_drop_per_net", "TQC"), ("policy_delay", "TD3"), ("target_entropy", "SAC"), ("clip_range", "PPO"),
               ("n_steps", "A2C"))  # fields only that algorithm saves, first match wins  # fmt: skip
    by_class = {"SACPolicy": "SAC", "TD3Policy": "TD3", "TQCPolicy": "TQC", "ActorCriticPolicy": "PPO or A2C"}
    algorithm = next((name for key, name in markers if key in data), by_class.get(module.group(1) if module else "", "?"))
    kwargs = {k: v for k, v in dict(data.get("policy_kwargs") or {}).items() if not k.startswith(":")}
    family = SAFE_SB3.get(module.group(1), (None, None))[1] if module else None
    obs_size, _ = _space(path, data, "observation_space")
    act_size, (low, high) = _space(path, data, "action_space")
    return {
        "algorithm": algorithm, "policy_class": module.group(1) if module else "?",
        "net_arch": kwargs.get("net_arch") or "the class's default", "activation": _class_text(kwargs.get("activation_fn")) or (family.__name__ if family else "?"),
        "observation_size": obs_size, "action_size": act_size, "action_low": low, "action_high": high,
    }  # fmt: skip


#: What the pickles of an SB3 zip's fields may name (read, never run, by :func:`foreign_globals`).
_SAFE_MODULES = ("stable_baselines3", "sb3_contrib", "gymnasium", "numpy", "torch", "collections", "builtins", "copyreg", "_codecs",
                 "cloudpickle", "abc")  # fmt: skip
_UNSAFE_NAMES = {"os", "sys", "subprocess", "system", "popen", "eval", "exec", "compile", "open", "__import__", "getattr",
                 "setattr", "delattr", "globals", "locals", "vars", "breakpoint", "input", "exit", "quit", "load", "loads"}  # fmt: skip


def foreign_globals(field) -> list[str]:
    """The ``module.name`` s a serialized (pickled) field would import or call that no SB3 policy needs, found by
    reading the pickle's opcodes (``pickletools``; nothing is unpickled). [] for a plain field."""
    import base64

    if not isinstance(field, dict) or ":serialized:" not in field:
        return []
    try:
        named = pickle_globals(base64.b64decode(field[":serialized:"]))
    except Exception:  # noqa: BLE001 -- a pickle that does not even parse is no SB3 field
        return ["an unreadable pickle"]
    return [f"{m}.{n}" for m, n in named if m.split(".")[0] not in _SAFE_MODULES or n.split(".")[-1] in _UNSAFE_NAMES]


def pickle_globals(data: bytes) -> list[tuple[str, str]]:
    """Every (module, name) a pickle imports, by walking its opcodes with a model of the stack that follows only
    strings (what GLOBAL and STACK_GLOBAL take their names from, memo included): the pickle is never run."""
    import pickletools

    stack: list = []
    memo: dict = {}
    found = []
    mark = object()
    for op, arg, _ in pickletools.genops(data):
        name = op.name
        if name == "MARK":
            stack.append(mark)
            continue
        if name in ("BINPUT", "LONG_BINPUT", "PUT"):
            memo[arg] = stack[-1] if stack else None
            continue
        if name == "MEMOIZE":
            memo[len(memo)] = stack[-1] if stack else None
            continue
        if name in ("BINGET", "LONG_BINGET", "GET"):
            stack.append(memo.get(arg))
            continue
        if name in ("GLOBAL", "INST"):
            module, attr = str(arg).split(" ", 1) if " " in str(arg) else (str(arg).split("\n")[0], "")
            found.append((module, attr))
        if name == "STACK_GLOBAL":
            module, attr = (stack[-2], stack[-1]) if len(stack) >= 2 else (None, None)
            found.append((str(module), str(attr)))
        before = op.stack_before
        if any(s.name == "stackslice" for s in before):  # pops to the last mark, and the mark
            while stack and stack[-1] is not mark:
                stack.pop()
            if stack:
                stack.pop()
            before = [s for s in before if s.name not in ("stackslice", "mark")]
        for _ in before:
            if stack:
                stack.pop()
        pushed = arg if name in ("SHORT_BINUNICODE", "BINUNICODE", "UNICODE", "BINUNICODE8", "SHORT_BINSTRING", "BINSTRING", "STRING") else None
        for _ in op.stack_after:
            stack.append(pushed)
    return found


def _class_text(value) -> str | None:
    """``Tanh`` from SB3's readable ``"<class 'torch.nn.modules.activation.Tanh'>"``."""
    found = re.search(r"\.(\w+)'>", str(value)) if value is not None else None
    return found.group(1) if found else None


def _activation_class(path: Path, name: str) -> type:
    if name not in _ACTIVATIONS:
        raise untrusted(path, f"its activation {name!r} is none xneuron knows ({', '.join(_ACTIVATIONS)}); or pass {setting('activation')}")
    return _ACTIVATIONS[name]


def _space(path: Path, data: dict, key: str) -> tuple[int, tuple[np.ndarray, np.ndarray]]:
    """A Box space's size and bounds (float32), from the readable fields SB3 writes beside its pickle."""
    field = data.get(key) or {}
    if "Box" not in str(field.get(":type:", "")) or len(field.get("_shape") or []) != 1:
        raise XNeuronError(f"{path}: its {key} is not a flat Box; xneuron needs continuous vector spaces")
    size = int(field["_shape"][0])
    try:
        bounds = tuple(np.array(str(field[b]).strip("[]").split(), np.float64).astype(np.float32) for b in ("low", "high"))
    except (KeyError, ValueError):
        raise untrusted(path, f"its {key} bounds are not readable as text") from None
    if any(b.shape != (size,) for b in bounds):
        raise untrusted(path, f"its {key} bounds are not readable as text")
    return size, bounds


def _indices(state: dict, prefix: str) -> list[int]:
    return sorted({int(k[len(prefix) :].split(".")[0]) for k in state if k.startswith(prefix) and k[len(prefix) :].split(".")[0].isdigit()})


def _linear(state: dict, prefix: str) -> nn.Linear:
    weight, bias = state.get(f"{prefix}.weight"), state.get(f"{prefix}.bias")
    if weight is None or weight.dim() != 2:
        raise XNeuronError(f"a stable-baselines3 zip lacks {prefix}.weight")
    linear = nn.Linear(weight.shape[1], weight.shape[0], bias=bias is not None)
    with torch.no_grad():
        linear.weight.copy_(weight)
        if bias is not None:
            linear.bias.copy_(bias)
    return linear


def load_sb3(path: Path, low: np.ndarray, high: np.ndarray) -> Policy:
    """A stable-baselines3 ``.zip`` through SB3's own loader (it unpickles the file: trusted files only).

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
    modules = sb3_actor_modules(sb3, path)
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
        file_sha256=file_fingerprint(path),
        linears=linears_of(modules),
    )


#: State-dict keys the deterministic actor never reads; an actor-only zip (``xneuron train``) omits them.
_NOT_ACTOR = ("critic.", "critic_target.", "value_net.", "mlp_extractor.value_net.", "log_std")


def _load_actor_weights(sb3: nn.Module, state: dict, path: Path) -> None:
    """Load a full SB3 state dict, or an actor-only one: missing critic/value weights are fine, actor ones not."""
    result = sb3.load_state_dict(state, strict=False)
    missing = [k for k in result.missing_keys if not k.startswith(_NOT_ACTOR)]
    if missing or result.unexpected_keys:
        bad = (missing or result.unexpected_keys)[0]
        raise XNeuronError(f"{path}: its weights do not fit its own policy class ({bad!r}); save it again with model.save()")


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
        file_sha256=file_fingerprint(path),
        linears=linears_of(list(net)),
    )


def load_torchscript(path: Path, low: np.ndarray, high: np.ndarray) -> Policy:
    """A TorchScript MLP (Linear and activation layers in order) mapping observations to actions (a program:
    trusted files only).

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
        file_sha256=file_fingerprint(path),
        linears=linears_of(layers),
    )
