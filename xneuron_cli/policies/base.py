"""A policy as xneuron sees it: an MLP actor whose hidden units, after their activation, are the neurons.

Interventions and edits are forward hooks on the activation modules: they add an offset to the activation
(or overwrite it) and record it, as in TransformerLens / nnsight; the weights are never changed. One thing
is replaced on the loaded modules: each Linear layer's ``forward`` is wrapped (:func:`_row_by_row`)
so that a lockstep forward (``act(..., by_row=True)``) computes every row as a batch-1 call would; outside
such a forward it is the layer's own ``forward``.

The hooks and wrappers hold the Policy only weakly and are removed by :meth:`Policy.close` (or the end of a
``with`` block, or the Policy being collected): a user's module wrapped by :meth:`Policy.from_module` is then as it
was. Scoped use, as TransformerLens and nnsight users know it::

    with policy.edited({"0:87": 6.8}):      # every forward inside adds 6.8 to neuron 0:87, the module's own calls too
        action = policy(obs)
    cache = policy.trace(obs)               # layer name -> activations, e.g. cache["0"][:, 87]
    with policy.hooks({"1": lambda h: h.clamp(max=0.5)}):
        action = policy(obs)
"""

from __future__ import annotations

import hashlib
import os
import threading
import weakref
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from torch import nn

from xneuron_cli.errors import XNeuronError
from xneuron_cli.neurons import flat_index, neuron_names

ACTIVATION_TYPES = (nn.Tanh, nn.ReLU, nn.ELU, nn.LeakyReLU, nn.GELU, nn.SiLU, nn.Sigmoid, nn.Softplus, nn.Mish)


def hidden_activations(modules: list[nn.Module]) -> list[nn.Module]:
    """The activation modules that feed another Linear layer (an output squash such as TD3's Tanh is not a neuron)."""
    last_linear = max((k for k, m in enumerate(modules) if isinstance(m, nn.Linear)), default=-1)
    return [m for k, m in enumerate(modules[:last_linear]) if isinstance(m, ACTIVATION_TYPES)]


def linears_of(modules: list[nn.Module]) -> list[nn.Module]:
    """The Linear layers among ``modules``, in order (each gets the row-by-row forward of lockstep)."""
    return [m for m in modules if isinstance(m, nn.Linear)]


def sb3_actor_modules(sb3: nn.Module, path: Path) -> list[nn.Module]:
    """The actor's layers in order: PPO/A2C's policy_net, SAC's latent_pi + mu, TD3's mu."""
    if hasattr(sb3, "mlp_extractor"):
        return [*sb3.mlp_extractor.policy_net, sb3.action_net]
    actor = getattr(sb3, "actor", None)
    if actor is not None and hasattr(actor, "latent_pi"):
        return [*actor.latent_pi, actor.mu]
    if actor is not None and isinstance(getattr(actor, "mu", None), nn.Sequential):
        return list(actor.mu)
    raise XNeuronError(f"{path}: {type(sb3).__name__} is not an MLP actor xneuron knows (PPO, A2C, SAC, TD3)")


def file_fingerprint(path: Path) -> str:
    """sha256 of a file (a play records its commands and script files'; stores made before policies were
    fingerprinted by their weights recorded their policy file's)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def weights_fingerprint(linears: list[nn.Module], activations: list[nn.Module], normalizer=None) -> str:
    """sha256 of what the actor computes with: its Linear layers' weights and biases in order, its hidden
    activations' kinds and its observation statistics. The same for a file and for the same model in memory, so a
    store made from one is continued with the other; a store records it and refuses other weights."""
    digest = hashlib.sha256(b"xneuron-weights-v1")
    for linear in linears:
        for tensor in (linear.weight, linear.bias):
            if tensor is not None:
                digest.update(str(tuple(tensor.shape)).encode())
                digest.update(tensor.detach().to(torch.float32).cpu().contiguous().numpy().tobytes())
    digest.update(",".join(type(m).__name__ for m in activations).encode())
    if normalizer is not None:
        digest.update(normalizer.fingerprint_bytes())
    return digest.hexdigest()


class Policy:
    """A deterministic MLP actor with hooked hidden activations.

    ``forward`` maps a float32 observation batch to the raw network action; ``postprocess`` maps that to
    the env's action (clip or unscale to the action bounds), as the policy's own library would.
    """

    def __init__(
        self,
        activations: list[nn.Module],
        forward: Callable[[torch.Tensor], torch.Tensor],
        postprocess: Callable[[np.ndarray], np.ndarray],
        obs_size: int,
        act_size: int,
        kind: str,
        source: str,
        fingerprint: str | None = None,
        linears: tuple[nn.Module, ...] | list[nn.Module] = (),
        normalizer=None,
        file_sha256: str | None = None,
    ) -> None:
        # xneuron's forwards are small MLP calls: intra-op threads cost far more than they give (measured
        # 4.1 ms vs 0.12 ms per call on 2 busy cores), so each forward runs on XNEURON_TORCH_THREADS (1)
        # threads, and the process's own setting is restored after it (0.3 us).
        self._threads = int(os.environ.get("XNEURON_TORCH_THREADS", "1"))
        self._forward = forward
        self._postprocess = postprocess
        self.obs_size, self.act_size = obs_size, act_size
        self.kind, self.source = kind, source
        self._activation_modules, self._linears = list(activations), list(linears)
        #: VecNormalize's observation statistics (``policies/normalize.py``), applied before the network; None: raw.
        self.normalizer = normalizer
        self.fingerprint = fingerprint or weights_fingerprint(self._linears, self._activation_modules, normalizer)
        self.file_sha256 = file_sha256  # what stores made before weight fingerprints recorded for a file
        self._offset: torch.Tensor | None = None
        self._overwrite: torch.Tensor | None = None
        self._standing: torch.Tensor | None = None  # (1, N): the offset of the `edited` blocks now open
        self._user_hooks: dict[int, list[Callable]] = {}  # layer -> the `hooks` blocks' functions, in order
        self._captured: list[torch.Tensor | None] = [None] * len(activations)
        self._lock = threading.RLock()  # a forward's offsets and captured activations live on self: one at a time
        self._bounds: list[tuple[int, int]] = []
        self._by_row = False
        self._chain_tail: Callable | bool | None = None  # offset_actions' fast path: its output tail, False: none, None: untried
        me = weakref.ref(self)  # the modules hold the Policy weakly: dropping it (or close) leaves them as they were
        handles = [module.register_forward_hook(_activation_hook(me, layer)) for layer, module in enumerate(activations)]
        restores = [_row_by_row(me, linear) for linear in linears]
        self._unhook = weakref.finalize(self, _unhook, handles, restores)
        with torch.inference_mode(), self._torch_threads():
            self._forward(torch.zeros(1, obs_size))
        sizes = [int(h.shape[-1]) for h in self._captured]  # type: ignore[union-attr]
        starts = np.cumsum([0, *sizes])
        self._bounds = [(int(starts[k]), int(starts[k + 1])) for k in range(len(sizes))]
        self.layer_sizes = sizes
        #: Layer names, as in neuron names ``L:i``: ``trace`` and ``hooks`` key layers by them.
        self.layer_names = [str(k) for k in range(len(sizes))]
        self.neuron_names = neuron_names(sizes)
        self.n_neurons = int(starts[-1])

    @contextmanager
    def _torch_threads(self):
        """torch's intra-op threads set to ours for one forward, then back to what the process had."""
        previous = torch.get_num_threads()
        if previous != self._threads:
            torch.set_num_threads(self._threads)
        try:
            yield
        finally:
            if previous != self._threads:
                torch.set_num_threads(previous)

    def _on_activation(self, layer: int, output: torch.Tensor) -> torch.Tensor:
        """A hidden activation as the forward goes on: the edits and user hooks applied, then recorded."""
        if self._bounds and (self._offset is not None or self._overwrite is not None or self._standing is not None):
            lo, hi = self._bounds[layer]
            if self._standing is not None:
                output = output + self._standing[:, lo:hi]
            if self._offset is not None:
                output = output + self._offset[:, lo:hi]
            if self._overwrite is not None:
                written = self._overwrite[:, lo:hi]
                output = torch.where(torch.isnan(written), output, written)
        for function in self._user_hooks.get(layer, ()):
            changed = function(output)
            output = output if changed is None else changed
        self._captured[layer] = output
        return output

    def act(
        self, obs: np.ndarray, offset: np.ndarray | None = None, overwrite: np.ndarray | None = None, by_row: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """Actions and (possibly edited) activations for an observation batch ``(B, obs)`` or one ``(obs,)``.

        ``offset`` ``(B, N)`` or ``(N,)`` is added to the activations, each row its own (X-neuron's edit);
        ``overwrite`` replaces them where it is not NaN (Policy Dissection's edit). ``None`` changes nothing.
        ``by_row`` does the Linear layers' matmuls one row at a time: slower, and each row is then what a
        batch-1 call gives, bit for bit (the rest of the forward is elementwise). Safe to call from several
        threads (intervene's lanes): the calls take turns.
        """
        self._check_open()
        single = np.ndim(obs) == 1
        if self.normalizer is not None:
            obs = self.normalizer(obs)
        x = torch.as_tensor(np.atleast_2d(obs), dtype=torch.float32)
        as_rows = lambda v: None if v is None else torch.as_tensor(np.atleast_2d(v), dtype=torch.float32)  # noqa: E731
        with self._lock:
            self._offset, self._overwrite = as_rows(offset), as_rows(overwrite)
            self._by_row = by_row
            try:
                with torch.inference_mode(), self._torch_threads():
                    raw = self._forward(x)
            finally:
                self._offset = self._overwrite = None
                self._by_row = False
            acts = torch.cat(self._captured, dim=1).numpy()  # type: ignore[arg-type]
        actions = self._postprocess(raw.numpy().astype(np.float32))
        return (actions[0], acts[0]) if single else (actions, acts)

    def _check_open(self) -> None:
        if self.closed:
            raise XNeuronError(f"{self.source}: this Policy is closed (its hooks are removed); load or wrap it again")

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """The env's action(s) for an observation (batch): what an agent loop needs."""
        return self.act(obs)[0]

    def offset_actions(self, obs: np.ndarray, magnitude: float) -> np.ndarray:
        """The actions ``(N, A)`` for one observation with ``magnitude`` added to each neuron alone (row n: neuron n),
        as ``act`` gives them up to float32 rounding: what the screen of ``intervene --screen`` starts from.

        On a plain MLP (Linear, activation, ..., Linear) a neuron's offset changes the next pre-activation by a
        rank-one term, so every row costs only the layers after its neuron: about one forward per layer instead
        of N full forwards. Whether the actor is one is checked once, against its own forward (with no offset, and
        with the first and the last neuron's); elsewhere (and inside ``edited``/``hooks`` blocks) it is N rows of
        ``act``."""
        self._check_open()
        obs = np.asarray(obs, np.float32)
        if not self.editing and self._chain_tail is not False:
            fast = self._chain_offsets(obs, magnitude)
            if fast is not None:
                return fast
        n = self.n_neurons
        return self.act(np.repeat(obs[None], n, axis=0), np.eye(n, dtype=np.float32) * magnitude)[0]

    def _chain_offsets(self, obs: np.ndarray, magnitude: float) -> np.ndarray | None:
        """:meth:`offset_actions` by rank-one updates, or None where the actor is not a plain chain of its Linear
        layers and activations (its own forward then gives other numbers)."""
        linears, acts = self._linears, self._activation_modules
        if len(linears) != len(acts) + 1:
            return None
        x = torch.as_tensor(np.atleast_2d(self.normalizer(obs) if self.normalizer is not None else obs), dtype=torch.float32)
        apply = lambda k, z: acts[k].forward(z)  # noqa: E731 (forward, not __call__: no hooks)
        linear = lambda k, a: torch.nn.functional.linear(a, linears[k].weight, linears[k].bias)  # noqa: E731
        with torch.inference_mode(), self._torch_threads():
            pre, a = [], x
            for k in range(len(acts)):
                pre.append(linear(k, a))
                a = apply(k, pre[-1])
            rows = []
            for layer in range(len(acts)):  # the neurons of ``layer``: their offset enters the next pre-activation
                z = pre[layer + 1] if layer + 1 < len(acts) else linear(len(acts), a)
                z = z + magnitude * linears[layer + 1].weight.t()  # (N_layer, next)
                for k in range(layer + 1, len(acts)):
                    z = linear(k + 1, apply(k, z))
                rows.append(z)
            plain = linear(len(acts), a)
            tail = self._chain_tail
            if tail is None:
                with self._lock:
                    own = self._forward(x)  # what follows the last Linear: nothing, a tanh squash, a (mean, log std) head's mean
                fits = lambda t: t(plain, self.act_size).shape == own.shape and torch.allclose(t(plain, self.act_size), own, atol=1e-6)  # noqa: E731
                tail = next((t for t in _TAILS if fits(t)), None)
            if tail is None:
                self._chain_tail = False
                return None
            raw = tail(torch.cat([*rows, plain]), self.act_size).numpy()
        actions = self._postprocess(raw.astype(np.float32))
        if self._chain_tail is None:  # the first call: the rows against the policy's own forward
            check = np.zeros((3, self.n_neurons), np.float32)  # no offset, the first neuron's, the last one's
            check[1, 0] = check[2, -1] = magnitude
            reference = self.act(np.repeat(obs[None], 3, axis=0), check)[0]
            self._chain_tail = tail if np.allclose(actions[[-1, 0, -2]], reference, rtol=1e-4, atol=1e-5) else False
            if self._chain_tail is False:
                return None
        return actions[:-1]

    def trace(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """The hidden activations of one forward, by layer name (``"0"``, ``"1"``, ...): ``trace(obs)["0"][..., 87]`` is
        neuron ``0:87``. Open ``edited`` and ``hooks`` blocks apply, as in the forward they trace."""
        activations = self.act(obs)[1]
        return {name: activations[..., lo:hi] for name, (lo, hi) in zip(self.layer_names, self._bounds)}

    @contextmanager
    def edited(self, edits) -> Iterator[Policy]:
        """Inside the block, every forward adds ``edits`` to the activations: ``{"0:87": 6.8}`` (neuron -> value added),
        an :class:`~xneuron_cli.store.records.EditResult` (its ``edits``) or a flat ``(N,)`` offset. The module's own calls
        (``net(x)`` on a wrapped module) are edited too; blocks nest and add. Steps that record a store refuse a
        policy with an edit on."""
        offset = torch.as_tensor(self.offset_of(edits), dtype=torch.float32)[None]
        with self._lock:
            previous = self._standing
            self._standing = offset if previous is None else previous + offset
        try:
            yield self
        finally:
            with self._lock:
                self._standing = previous

    @contextmanager
    def hooks(self, functions: Mapping[str | int, Callable[[torch.Tensor], torch.Tensor | None]]) -> Iterator[Policy]:
        """Inside the block, ``functions[layer](activations)`` runs on each forward's activations of that layer (after
        the edits) and may return a replacement; all are removed on exit, whatever happens inside."""
        added = []
        for name, function in functions.items():
            if str(name) not in self.layer_names:
                raise XNeuronError(f"layer {name!r} does not exist; this policy's layers are {', '.join(self.layer_names)}")
            added.append((int(name), function))
        with self._lock:
            for layer, function in added:
                self._user_hooks.setdefault(layer, []).append(function)
        try:
            yield self
        finally:
            with self._lock:
                for layer, function in added:
                    self._user_hooks[layer].remove(function)
                    if not self._user_hooks[layer]:
                        del self._user_hooks[layer]

    @property
    def editing(self) -> bool:
        """Whether an ``edited`` or ``hooks`` block is open (the policy then computes something else than its weights)."""
        return self._standing is not None or bool(self._user_hooks)

    def offset_of(self, edits) -> np.ndarray:
        """The flat ``(N,)`` offset of ``edits`` (neuron name -> value, an EditResult, or already an offset)."""
        edits = getattr(edits, "edits", edits)
        if isinstance(edits, Mapping):
            offset = np.zeros(self.n_neurons, np.float64)
            for name, value in edits.items():
                offset[flat_index(name, self.layer_sizes)] += float(value)
            return offset
        offset = np.asarray(edits, np.float64)
        if offset.shape != (self.n_neurons,):
            raise XNeuronError(f"an offset of shape {offset.shape} for a policy of {self.n_neurons} neurons; give ({self.n_neurons},)")
        return offset

    @property
    def closed(self) -> bool:
        return not self._unhook.alive

    def close(self) -> None:
        """Remove the hooks and Linear wrappers from the modules: a wrapped user module is as it was. Idempotent."""
        self._unhook()

    def __enter__(self) -> Policy:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        layers = "x".join(map(str, self.layer_sizes))
        state = ", closed" if self.closed else (", edited" if self.editing else "")
        return (f"Policy({self.source!r}, kind={self.kind!r}, obs={self.obs_size}, act={self.act_size}, hidden={layers}, "
                f"fingerprint={self.fingerprint[:12]!r}{state})")  # fmt: skip

    @classmethod
    def from_module(cls, module: nn.Module, action_low, action_high, obs_size: int | None = None, squashed: bool = False) -> Policy:
        """Wrap an in-memory torch MLP (Linear and activation layers, e.g. an ``nn.Sequential``) with the same named
        hooks: ``module(obs)`` is the raw action, clipped to the bounds (``squashed``: a tanh output, mapped onto them).

        Its weights are its fingerprint (:func:`weights_fingerprint`), so stores made with it refuse other weights, as
        for files, and take a file with the same weights. ``close()`` (or ``with Policy.from_module(net) as policy:``)
        removes every hook and wrapper xneuron put on ``net``.
        """
        layers = [m for m in module.modules() if isinstance(m, (nn.Linear, *ACTIVATION_TYPES))]
        linears = [m for m in layers if isinstance(m, nn.Linear)]
        if not linears:
            raise XNeuronError(f"{type(module).__name__} has no Linear layer; xneuron hooks MLP actors")
        low, high = np.asarray(action_low, np.float32), np.asarray(action_high, np.float32)
        post = squash_to_bounds(low, high) if squashed else clip_to_bounds(low, high)
        module.eval()
        return cls(hidden_activations(layers), module, post, obs_size or linears[0].in_features, linears[-1].out_features,
                   f"module:{type(module).__name__}", f"<in-memory {type(module).__name__}>", None, linears)  # fmt: skip

    @classmethod
    def from_sb3(cls, model) -> Policy:
        """Wrap an in-memory stable-baselines3 model (PPO, A2C, SAC, TD3, sb3-contrib's TQC with an MLP actor),
        deterministic action, as ``load_policy`` wraps a saved one; observations are normalised as its env's
        ``VecNormalize`` (if it has one) normalises them in evaluation. Its fingerprint is that of the saved model
        (and ``vecnormalize.pkl``), so a store made with one is continued with the other."""
        from xneuron_cli.policies.normalize import ObservationNormalizer

        sb3 = model.policy
        sb3.set_training_mode(False)
        modules = sb3_actor_modules(sb3, Path(f"<in-memory {type(model).__name__}>"))
        space = model.action_space
        post = squash_to_bounds(space.low, space.high) if sb3.squash_output else clip_to_bounds(space.low, space.high)
        vec = model.get_vec_normalize_env() if hasattr(model, "get_vec_normalize_env") else None
        normalizer = None
        if vec is not None and vec.norm_obs:
            rms = vec.obs_rms
            normalizer = ObservationNormalizer(np.array(rms.mean, np.float64), np.array(rms.var, np.float64), float(vec.epsilon),
                                               float(vec.clip_obs), "<in-memory VecNormalize>")  # fmt: skip
        return cls(hidden_activations(modules), lambda x: sb3._predict(x, deterministic=True), post,
                   int(np.prod(model.observation_space.shape)), int(space.shape[0]), f"sb3:{type(sb3).__name__}",
                   f"<in-memory {type(model).__name__}>", None, linears_of(modules), normalizer)  # fmt: skip

    def normalized(self, normalizer) -> Policy:
        """This policy with observation statistics (``None``: raw observations); its fingerprint follows."""
        if normalizer is not None and normalizer.size != self.obs_size:
            raise XNeuronError(f"{normalizer.source} normalises {normalizer.size} observations but the policy takes {self.obs_size}; "
                               "pass the vecnormalize.pkl saved with this model")  # fmt: skip
        self.normalizer = normalizer
        self.fingerprint = weights_fingerprint(self._linears, self._activation_modules, normalizer)
        return self

    def describe(self) -> dict:
        """What the store records about the policy."""
        return {
            "source": self.source,
            "kind": self.kind,
            "fingerprint": self.fingerprint,
            **({"normalizer": self.normalizer.describe()} if self.normalizer is not None else {}),
            "obs_size": self.obs_size,
            "act_size": self.act_size,
            "layer_sizes": self.layer_sizes,
        }


#: What a policy's forward may do after its last Linear layer (``Policy.offset_actions`` finds which by comparison).
_TAILS = (lambda z, a: z, lambda z, a: torch.tanh(z), lambda z, a: z[:, :a], lambda z, a: torch.tanh(z[:, :a]))


def squash_to_bounds(low: np.ndarray, high: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """Map a tanh-squashed action in [-1, 1] to the env's bounds (SB3 ``unscale_action``, RLlib ``unsquash``)."""
    low, high = np.asarray(low, np.float32), np.asarray(high, np.float32)
    return lambda a: (low + 0.5 * (a + 1.0) * (high - low)).astype(np.float32)


def clip_to_bounds(low: np.ndarray, high: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """Clip an unsquashed action to the env's bounds, as SB3's ``predict`` does for Gaussian policies."""
    low, high = np.asarray(low, np.float32), np.asarray(high, np.float32)
    return lambda a: np.clip(a, low, high).astype(np.float32)


def _activation_hook(policy: weakref.ref, layer: int) -> Callable:
    """The forward hook on hidden layer ``layer``'s activation module; it holds the Policy weakly."""

    def hook(module: nn.Module, inputs: tuple, output: torch.Tensor) -> torch.Tensor | None:
        owner = policy()
        return None if owner is None else owner._on_activation(layer, output)

    return hook


def _row_by_row(policy: weakref.ref, linear: nn.Module) -> Callable[[], None]:
    """Let ``linear`` compute each row of a batch as a batch-1 call would while ``act(..., by_row=True)`` runs; returns
    the function that puts its own ``forward`` back.

    A batched matmul rounds differently from a batch-1 one in the last bits of float32 (another BLAS
    kernel), and a branch's physics can amplify that. ``baddbmm`` over (1, K) rows is fast and usually
    the batch-1 kernel; whether it is, is checked once per batch size against a loop of batch-1 calls,
    and the loop is used where it is not.
    """
    had_own = "forward" in vars(linear)
    plain, same = linear.forward, {}  # same: batch size -> whether baddbmm gives the batch-1 rows

    def rows(x: torch.Tensor) -> torch.Tensor:
        return torch.cat([plain(row) for row in x.split(1)])

    def batched(x: torch.Tensor) -> torch.Tensor:
        weight = linear.weight.t().expand(len(x), *linear.weight.t().shape)
        if linear.bias is None:
            return torch.bmm(x[:, None, :], weight)[:, 0]
        return torch.baddbmm(linear.bias.expand(len(x), 1, -1), x[:, None, :], weight)[:, 0]

    def forward(x: torch.Tensor) -> torch.Tensor:
        owner = policy()
        if owner is None or not owner._by_row or x.dim() != 2 or len(x) == 1:
            return plain(x)
        if len(x) not in same:
            same[len(x)] = torch.equal(batched(x), rows(x))
        return batched(x) if same[len(x)] else rows(x)

    linear.forward = forward

    def restore() -> None:
        if vars(linear).get("forward") is forward:
            if had_own:
                linear.forward = plain
            else:
                del linear.forward

    return restore


def _unhook(handles: list, restores: list[Callable[[], None]]) -> None:
    """Remove a Policy's hooks and wrappers (runs once: on close or when the Policy is collected)."""
    for handle in handles:
        handle.remove()
    for restore in reversed(restores):
        restore()
