"""xneuron's gymnasium envs, registered when ``xneuron_cli`` is imported (cheap: each env's module is imported
only on its first ``gymnasium.make``)."""

from __future__ import annotations

#: The driving env (``xneuron_cli/envs/driving/``), as ``--env metadrive-like`` runs it.
METADRIVE_LIKE = "xneuron/MetaDriveLike-v0"
#: The body-frame walk-forward Ant (``xneuron_cli/envs/mujoco/ant_bodyframe.py``).
ANT_BODYFRAME = "xneuron/AntBodyFrame-v0"


def register_envs() -> None:
    import gymnasium as gym

    if METADRIVE_LIKE not in gym.registry:
        gym.register(METADRIVE_LIKE, entry_point="xneuron_cli.envs.driving:make_env")
    if ANT_BODYFRAME not in gym.registry:
        gym.register(ANT_BODYFRAME, entry_point="xneuron_cli.envs.mujoco.ant_bodyframe:AntBodyFrameEnv", max_episode_steps=1000)
