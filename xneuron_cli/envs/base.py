"""What xneuron needs from an environment: steps, kinematic attributes, and exact branching.

An :class:`Env` wraps one gymnasium env. Besides ``reset``/``step`` it names the attributes it measures and
can ``snapshot``/``restore`` its exact simulator state, which ``intervene`` and ``edit`` use to branch
counterfactual futures from a moment of a recorded episode without re-running the episode.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from xneuron_cli.errors import XNeuronError


#: Attributes that are angles: their changes are taken modulo 2 pi, into (-pi, pi].
ANGLES = ("heading",)


def attribute_change(edited: np.ndarray, baseline: np.ndarray, names: list[str]) -> np.ndarray:
    """``edited - baseline`` over the last axis (attributes), angles (``ANGLES``) wrapped to (-pi, pi]: a
    walker that turns past +-pi has changed its heading a little, not by 2 pi. Every change of attributes
    xneuron computes goes through here."""
    change = np.asarray(edited, np.float64) - baseline
    for m, name in enumerate(names):
        if name in ANGLES:  # only what lies outside (-pi, pi] is wrapped: the rest keeps its exact bits
            c = change[..., m]
            change[..., m] = np.where((c > np.pi) | (c <= -np.pi), np.pi - np.remainder(np.pi - c, 2 * np.pi), c)
    return change


class Env:
    """Base adapter. Subclasses set ``attribute_names``/``attribute_units`` and implement the four hooks."""

    name: str
    attribute_names: list[str]
    attribute_units: list[str]

    def __init__(self, gym_env: Any, name: str) -> None:
        self.env = gym_env
        self.name = name
        space = gym_env.action_space
        if not hasattr(space, "low") or len(space.shape) != 1:
            raise ValueError(f"{name} has a {type(space).__name__} action space; xneuron needs a continuous Box")
        self.action_low = np.asarray(space.low, np.float32)
        self.action_high = np.asarray(space.high, np.float32)
        self.observation_size = int(np.prod(gym_env.observation_space.shape))

    @property
    def observation_mirror(self) -> tuple[tuple[int, ...], tuple[float, ...]] | None:
        """The left-right reflection of the observation (a signed permutation) the gymnasium env declares, if any."""
        return getattr(self.env.unwrapped, "observation_mirror", None)

    @property
    def attribute_mirror(self) -> tuple[tuple[int, ...], tuple[float, ...]] | None:
        """The same reflection on the attributes, where the env knows it (None: it does not)."""
        return None

    def reset(self, seed: int) -> np.ndarray:
        obs, _ = self.env.reset(seed=int(seed))
        return np.asarray(obs, np.float32).ravel()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, dict]:
        """One step; ``done`` is the env's own termination (time limits are xneuron's, via ``--steps``)."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.terminated = bool(terminated)
        return np.asarray(obs, np.float32).ravel(), float(reward), bool(terminated or truncated), info

    def failed(self, info: dict) -> bool:
        """Whether the last step was a failure (``evaluate``'s "crashes or falls"): here the env's own
        termination, which for gymnasium's locomotion envs means the body became unhealthy (fell)."""
        return bool(getattr(self, "terminated", False))

    def attributes(self) -> np.ndarray:
        """The kinematic attributes after the last step, float64, in ``attribute_names`` order."""
        raise NotImplementedError

    #: The length of ``snapshot()`` where it is a flat float64 vector (then ``rollout`` records it at every
    #: step and the later steps restore it rather than replaying the episode); None for other states.
    state_size: int | None = None

    def snapshot(self) -> Any:
        """The exact simulator state now, restorable any number of times."""
        raise NotImplementedError

    def restore(self, state: Any) -> None:
        raise NotImplementedError

    #: Whether ``restore_many``/``step_many`` are implemented: ``intervene`` then runs the branches that
    #: share a moment in lockstep, with one batched policy forward per step.
    lockstep = False
    #: Lanes of lockstep branches worth running in threads at once: > 1 where ``step_many`` releases the GIL
    #: for its physics, so that one lane's policy forward overlaps another's physics.
    lanes = 1
    #: Whether the body has a free root joint (a walker on open ground, with ``root_position``/``root_yaw``).
    free_root = False

    def restore_many(self, states: list[Any]) -> None:
        """Set branches ``0..len(states)-1`` (kept by the env, reused across calls) to one state each."""
        raise NotImplementedError

    def step_many(self, rows: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Step branches ``rows`` with ``actions`` (one row each): observations, ``done``, attributes and
        ``failed`` (what :meth:`failed` says of the step), one row each.

        Each row is what ``step`` then ``attributes`` would give for that branch alone.
        """
        raise NotImplementedError

    def close(self) -> None:
        self.env.close()

    def describe(self) -> dict:
        return {
            "attributes": [{"name": n, "unit": u} for n, u in zip(self.attribute_names, self.attribute_units)],
            "observation_size": self.observation_size,
            "action_size": int(self.action_low.size),
        }

    # -- pictures ------------------------------------------------------------------------------------------

    def frame(self) -> np.ndarray:
        """The current picture of the env as (H, W, 3) uint8 (an env made with ``render_mode="rgb_array"``); a
        one-line error where it cannot render off-screen. Videos and the play window both take it from here."""
        try:
            image = self.env.render()
        except Exception as exc:  # noqa: BLE001 -- GL back ends fail with many types; the message is what helps
            gl = os.environ.get("MUJOCO_GL", "")
            hint = f" (MUJOCO_GL={gl or 'unset'}; MuJoCo needs MUJOCO_GL=osmesa and `apt-get install libosmesa6`, or MUJOCO_GL=egl)"
            text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise XNeuronError(f"cannot render {self.name}: {text}{hint if self.name.startswith('gym:') else ''}") from None
        if image is None:
            raise XNeuronError(f"{self.name} rendered nothing; it needs render_mode='rgb_array'")
        return np.ascontiguousarray(np.asarray(image, np.uint8)[..., :3])

    def real_time_fps(self) -> float | None:
        """Steps per second of simulated time: the env's policy frequency (metadrive-like), else 1 / its step's
        ``dt`` (MuJoCo); None where it says neither."""
        inner = self.env
        config = getattr(inner, "config", None)
        if isinstance(config, dict) and "policy_frequency" in config:
            return float(config["policy_frequency"])
        dt = getattr(inner, "dt", None)
        return float(1.0 / dt) if dt else None
