"""xneuron: interpret, locate and edit the neurons of trained reinforcement-learning policies (X-neuron).

The pipeline, one function per step (each reads and writes a :class:`Store`)::

    from xneuron_cli import Store, rollout, intervene, interpret, locate, edit, load_target

    store = Store("runs/drive")
    rollout(store, "metadrive-like", "metadrive-like", episodes=4, steps=120)
    intervene(store)
    interpret(store)
    target = load_target("turn_left")        # a file, or a bundled example target by name
    locate(store, target)
    result, _ = edit(store, target)

Importing the package changes nothing in the process (no environment variables, no torch settings); it
registers xneuron's gymnasium envs (``xneuron/MetaDriveLike-v0``, ``xneuron/AntBodyFrame-v0``). MuJoCo
rendering needs ``MUJOCO_GL`` set before MuJoCo is first imported (``osmesa`` or ``egl`` headless); the
``xneuron`` command sets ``osmesa`` where it is unset.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.2.0"

#: The public API: name -> the module that defines it (imported on first use, so ``import xneuron_cli`` is cheap).
_API = {
    "Store": "xneuron_cli.store",
    "rollout": "xneuron_cli.rollout",
    "intervene": "xneuron_cli.intervene",
    "interpret": "xneuron_cli.interpret",
    "locate": "xneuron_cli.locate",
    "edit": "xneuron_cli.edit",
    "dissect": "xneuron_cli.dissect",
    "evaluate": "xneuron_cli.evaluate",
    "load_target": "xneuron_cli.config",
    "Target": "xneuron_cli.config",
    "Policy": "xneuron_cli.policies",
    "load_policy": "xneuron_cli.policies",
    "trusting": "xneuron_cli.policies",
    "make_env": "xneuron_cli.envs",
    "Env": "xneuron_cli.envs",
    "CommandedEnv": "xneuron_cli.api",
    "CommandsFile": "xneuron_cli.control",
    "XNeuronError": "xneuron_cli.errors",
}
__all__ = [*_API, "__version__"]


def __getattr__(name: str) -> Any:
    if name in _API:
        value = getattr(importlib.import_module(_API[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'xneuron_cli' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)


def _register() -> None:
    from xneuron_cli.envs.registration import register_envs

    register_envs()


_register()
