"""Opening the env and policy a store was made with, and checking they fit each other."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from xneuron_cli.envs import Env, make_env
from xneuron_cli.errors import XNeuronError
from xneuron_cli.policies import BUNDLED, Policy, load_policy
from xneuron_cli.store import Store

#: A progress callback: called with the number of work items just finished.
Progress = Callable[[int], None]


def open_pair(env_spec: str, env_kwargs: dict, policy_spec: str | Policy, activation: str | None = None) -> tuple[Env, Policy]:
    """Make the env and load the policy (or take an in-memory :class:`Policy`); refuse a policy whose input size
    does not match the env.

    ``activation`` names the hidden activation of an SB3 zip that does not say it in plain text.
    """
    env = make_env(env_spec, env_kwargs)
    if isinstance(policy_spec, Policy):
        policy = policy_spec
    else:
        try:
            policy = load_policy(policy_spec, env.action_low, env.action_high, activation=activation)
        except BaseException:
            env.close()
            raise
    if policy.obs_size != env.observation_size:
        env.close()
        raise XNeuronError(
            f"policy {policy_spec} expects {policy.obs_size} observations but {env_spec} gives {env.observation_size}; "
            "use the env (and --env-kwargs) the policy was trained on"
        )
    return env, policy


def open_from_store(store: Store, policy_spec: str | Policy | None = None) -> tuple[Env, Policy]:
    """The env and policy of the store's rollout; ``policy_spec`` overrides a moved policy file (same weights), or
    is the in-memory :class:`Policy` the rollout was made with."""
    rollout = store.group("rollout")
    config = rollout.attrs["config"]
    recorded = rollout.attrs["policy"]
    if policy_spec is None and recorded.startswith("<in-memory"):
        raise XNeuronError(f"{store.path} was made with an in-memory policy; pass it again (policy=...)")
    if policy_spec is None and recorded not in BUNDLED and not Path(recorded).exists():
        raise XNeuronError(f"the policy {store.path} was made with, {recorded}, is gone; pass --policy with that file (same weights)")
    env, policy = open_pair(config["env"], config["env_kwargs"], policy_spec or recorded, rollout.attrs.get("policy_activation"))
    if policy.fingerprint != config["policy_fingerprint"]:
        env.close()
        raise XNeuronError(
            f"policy {policy.source} has other weights than the one {store.path} was made with; "
            "pass --policy with the original file or rerun rollout with --force"
        )
    if list(rollout.attrs["attribute_names"]) != list(env.attribute_names):
        env.close()
        raise XNeuronError(
            f"{store.path} was recorded with other attributes than {config['env']} measures in this version "
            f"({len(rollout.attrs['attribute_names'])} then, {len(env.attribute_names)} now); rerun rollout with --force"
        )
    return env, policy


def recorded_snapshot(rollout, s: int, t: int) -> tuple | None:
    """``(state, obs)`` before the action at step ``t`` of episode ``s``, read from the rollout's recorded
    states; None for a rollout without them (an env whose state is not a flat vector, or an older store)."""
    if "states" not in rollout:
        return None
    state = rollout["states"][s, t]
    return None if np.isnan(state).any() else (state, rollout["observations"][s, t])


def replay(
    env: Env, seed: int, actions: np.ndarray, observations: np.ndarray, until: int, stops: set[int], start: tuple | None = None
) -> dict:
    """Replay a recorded episode's actions up to step ``until``; snapshot ``(state, obs)`` at each step in ``stops``.

    Each replayed observation must equal the recorded one bit for bit: that is what makes a branch from
    the snapshot a faithful counterfactual of the recorded episode. ``start`` ``(t, (state, obs))``, an
    earlier snapshot of this episode, replays from step t instead of from reset.
    """
    first, obs = 0, None
    if start is None:
        obs = env.reset(seed)
    else:
        first, (state, obs) = start
        env.restore(state)
    snapshots = {}
    for t in range(first, until + 1):
        if not np.array_equal(obs, observations[t]):
            raise XNeuronError(
                f"{env.name} did not replay episode seed {seed} exactly at step {t}: the env is not deterministic "
                "given its seed, so xneuron cannot branch from it"
            )
        if t in stops:
            snapshots[t] = (env.snapshot(), obs)
        if t < until:
            obs, _, _, _ = env.step(actions[t])
    return snapshots
