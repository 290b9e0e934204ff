"""Environment registry: ``metadrive-like`` and ``gym:<ID>`` become an xneuron :class:`Env`."""

from __future__ import annotations

import contextlib
import os
import sys
import warnings
from typing import Any

from xneuron_cli.envs.base import Env
from xneuron_cli.errors import XNeuronError, setting

#: Envs ``xneuron envs`` describes by default, with the kwargs they are used with.
KNOWN: dict[str, dict[str, Any]] = {
    "metadrive-like": {"kwargs": {}},
    "gym:Walker2d-v5": {"kwargs": {}},
    "gym:Ant-v4": {"kwargs": {"use_contact_forces": True}},
    "gym:Ant-v5": {"kwargs": {}},
    "gym:HalfCheetah-v5": {"kwargs": {}},
    "gym:BipedalWalker-v3": {"kwargs": {}},
    "gym:xneuron/AntBodyFrame-v0": {"kwargs": {}},
}


from xneuron_cli.envs.registration import ANT_BODYFRAME, METADRIVE_LIKE, register_envs  # noqa: E402,F401


def make_env(spec: str, kwargs: dict[str, Any] | None = None) -> Env:
    """Build the env named by ``spec``: ``metadrive-like`` or ``gym:<ID>`` (any gymnasium id)."""
    kwargs = dict(kwargs or {})
    if spec == "metadrive-like":
        if kwargs.get("render_mode") and not os.environ.get("DISPLAY"):  # headless: pygame needs SDL's dummy driver
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        from xneuron_cli.envs.driving import make_env as make_driving
        from xneuron_cli.envs.driving.adapter import DrivingEnv

        try:
            return DrivingEnv(make_driving(**kwargs), spec)
        except TypeError as exc:
            raise XNeuronError(f"bad {setting('env_kwargs')} for metadrive-like: {exc}") from None
    if spec.startswith("gym:"):
        return _make_gym(spec, spec[4:], kwargs)
    raise XNeuronError(f"unknown env {spec!r}; use metadrive-like or gym:<ID> (e.g. gym:Walker2d-v5); `xneuron envs` lists them")


def make_gym(env_id: str, kwargs: dict[str, Any]) -> Any:
    """``gymnasium.make(env_id, **kwargs)``, unwrapped, with one-line errors for an unknown id, bad kwargs or a missing package."""
    import gymnasium as gym

    try:
        with warnings.catch_warnings(), _quiet_mujoco_compiler():
            warnings.simplefilter("ignore")
            return gym.make(env_id, **kwargs).unwrapped
    except gym.error.Error as exc:
        raise XNeuronError(f"cannot make gymnasium env {env_id!r}: {str(exc).splitlines()[0]}") from None
    except (TypeError, ValueError) as exc:
        raise XNeuronError(f"bad {setting('env_kwargs')} for {env_id}: {exc}") from None
    except ImportError as exc:
        raise XNeuronError(f"{env_id} needs a package that is not installed: {exc}") from None


@contextlib.contextmanager
def _quiet_mujoco_compiler():
    """MuJoCo's deprecation warnings about an env's XML while it compiles (gymnasium HalfCheetah's
    ``settotalmass``) are nothing the user can act on: drop those; print any other warning, as MuJoCo would."""
    try:
        import mujoco
    except ImportError:
        yield
        return
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda message: None if "deprecated" in message else print(f"WARNING: {message}", file=sys.stderr))
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)


def _make_gym(spec: str, env_id: str, kwargs: dict[str, Any]) -> Env:
    from xneuron_cli.envs.replay_env import Box2DWalkerEnv, ReplayEnv

    def factory() -> Any:
        return make_gym(env_id, kwargs)

    gym_env = factory()
    try:
        if hasattr(gym_env, "model") and hasattr(gym_env, "data"):
            from xneuron_cli.envs.mujoco.env import MujocoEnv

            return MujocoEnv(gym_env, spec)
        gym_env.close()
        if "box2d" in type(gym_env).__module__ and "Walker" in type(gym_env).__name__:
            return Box2DWalkerEnv(factory, spec)
        return ReplayEnv(factory, spec)
    except ValueError as exc:
        raise XNeuronError(str(exc)) from None
