"""xneuron: interpret, locate and edit the neurons of trained reinforcement-learning policies (X-neuron).

The pipeline, one function per step (each reads and writes a :class:`Store`, and takes its config model)::

    from xneuron_cli import LocateConfig, RolloutConfig, Store, apply, edit, interpret, intervene, load_policy, locate, rollout

    store = Store("runs/drive")
    rollout(store, RolloutConfig(env="metadrive-like", episodes=4, steps=120), "metadrive-like")
    intervene(store)
    interpret(store)
    locate(store, "turn_left", LocateConfig(top=5))   # a Target, a file, or a bundled target by name
    result = edit(store, "turn_left")        # an EditResult (.ran, .cached; located first if need be)

    policy = load_policy("metadrive-like", low, high)
    with policy.edited(result):              # scoped: every forward inside is the edited agent's
        action = policy(obs)
    env = apply(result, gym.make("xneuron/MetaDriveLike-v0"), policy)   # or on at its steps, in one's own loop

The package's folders, bottom up (each imports only from the ones before it; tests/test_layout.py checks it):
``errors``/``neurons``/``config``/``version`` (leaves), ``store`` (the run store and its typed records), ``envs``,
``policies``, ``sim`` (opening pairs, snapshots, the branching engine, work units), ``method`` (the paper's
steps in order), ``baselines`` (Policy Dissection), ``outputs`` (plots, report, videos), ``commands`` (commands
files, the commanded agent, ``xneuron play``), ``experiments`` (evaluation suites, control experiments,
precision), ``training`` and ``cli``.

Importing the package changes nothing in the process (no environment variables, no torch settings); it
registers xneuron's gymnasium envs (``xneuron/MetaDriveLike-v0``, ``xneuron/AntBodyFrame-v0``). MuJoCo
rendering needs ``MUJOCO_GL`` set before MuJoCo is first imported (``osmesa`` or ``egl`` headless); the
``xneuron`` command sets ``osmesa`` where it is unset.
"""

from __future__ import annotations

import importlib
from typing import Any

from xneuron_cli.version import __version__

#: The public API: name -> the module that defines it (imported on first use, so ``import xneuron_cli`` is cheap).
_API = {
    "Store": "xneuron_cli.store.zarr_store",
    "rollout": "xneuron_cli.method.rollout",
    "features": "xneuron_cli.method.features",
    "directions": "xneuron_cli.method.directions",
    "intervene": "xneuron_cli.method.intervene",
    "interpret": "xneuron_cli.method.interpret",
    "locate": "xneuron_cli.method.locate",
    "edit": "xneuron_cli.method.edit",
    "dissect": "xneuron_cli.baselines.dissect",
    "evaluate": "xneuron_cli.experiments.suites",
    "load_target": "xneuron_cli.config",
    "Target": "xneuron_cli.config",
    "RolloutConfig": "xneuron_cli.config",
    "InterveneConfig": "xneuron_cli.config",
    "FeaturesConfig": "xneuron_cli.config",
    "DirectionsConfig": "xneuron_cli.config",
    "LocateConfig": "xneuron_cli.config",
    "EditConfig": "xneuron_cli.config",
    "DissectConfig": "xneuron_cli.config",
    "Runtime": "xneuron_cli.sim.units",
    "EditResult": "xneuron_cli.store.records",
    "RolloutInfo": "xneuron_cli.store.records",
    "InterveneInfo": "xneuron_cli.store.records",
    "FeaturesInfo": "xneuron_cli.store.records",
    "DirectionsInfo": "xneuron_cli.store.records",
    "InterpretInfo": "xneuron_cli.store.records",
    "Ranking": "xneuron_cli.store.records",
    "Matches": "xneuron_cli.store.records",
    "Edit": "xneuron_cli.sim.branching",
    "Policy": "xneuron_cli.policies",
    "load_policy": "xneuron_cli.policies",
    "trusting": "xneuron_cli.policies",
    "make_env": "xneuron_cli.envs",
    "Env": "xneuron_cli.envs",
    "CommandedEnv": "xneuron_cli.commands.gym_env",
    "EditedEnv": "xneuron_cli.commands.gym_env",
    "apply": "xneuron_cli.commands.gym_env",
    "CommandsFile": "xneuron_cli.commands.files",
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
