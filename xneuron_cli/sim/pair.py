"""Opening an env with its policy, and the env and policy a store was made with: the checks that they fit."""

from __future__ import annotations

from pathlib import Path

from xneuron_cli.envs import Env, make_env
from xneuron_cli.errors import XNeuronError, setting
from xneuron_cli.policies import BUNDLED, Policy, load_policy
from xneuron_cli.store import Store
from xneuron_cli.store.records import RolloutInfo


def fit_policy(env: Env, policy: str | Policy, activation: str | None = None, normalizer: str | None = None) -> Policy:
    """``policy`` for ``env``: a spec loaded with the env's action bounds, or the in-memory :class:`Policy`; refused
    in one line when its input size is not the env's observation size.

    ``activation`` names the hidden activation of an SB3 zip that does not say it in plain text; ``normalizer`` a
    ``vecnormalize.pkl`` not saved beside the model.
    """
    if isinstance(policy, Policy) and (policy.closed or policy.editing):
        state = "closed" if policy.closed else "inside an edited() or hooks() block"
        raise XNeuronError(f"policy {policy.source} is {state}; run xneuron's steps on the policy as its weights make it, outside such blocks")
    loaded = policy if isinstance(policy, Policy) else load_policy(policy, env.action_low, env.action_high, activation=activation,
                                                                    normalizer=normalizer)  # fmt: skip
    if loaded.obs_size != env.observation_size:
        raise XNeuronError(
            f"policy {policy if isinstance(policy, str) else loaded.source} expects {loaded.obs_size} observations but "
            f"{env.name} gives {env.observation_size}; use the env (and {setting('env_kwargs')}) the policy was trained on"
        )
    return loaded


def open_pair(env_spec: str, env_kwargs: dict, policy_spec: str | Policy, activation: str | None = None,
              normalizer: str | None = None) -> tuple[Env, Policy]:  # fmt: skip
    """Make the env and load the policy (or take an in-memory :class:`Policy`) that fits it (:func:`fit_policy`)."""
    env = make_env(env_spec, env_kwargs)
    try:
        return env, fit_policy(env, policy_spec, activation, normalizer)
    except BaseException:
        env.close()
        raise


def open_from_store(store: Store, policy_spec: str | Policy | None = None, render: bool = False) -> tuple[Env, Policy]:
    """The env and policy of the store's rollout; ``policy_spec`` overrides a moved policy file (same weights), or
    is the in-memory :class:`Policy` the rollout was made with. ``render``: the env renders to arrays (videos)."""
    info = RolloutInfo.read(store)
    recorded = info.policy
    if policy_spec is None and recorded.startswith("<in-memory"):
        raise XNeuronError(f"{store.path} was made with an in-memory policy; pass it again, with "
                           f"{setting('policy', 'FILE', python='Runtime(policy=...)')}: a file with its weights (or the Policy itself)")  # fmt: skip
    if policy_spec is None and recorded not in BUNDLED and not Path(recorded).exists():
        raise XNeuronError(f"the policy {store.path} was made with, {recorded}, is gone; pass {setting('policy')} with that file (same weights)")
    kwargs = {**info.env_kwargs, "render_mode": "rgb_array"} if render else info.env_kwargs
    env, policy = open_pair(info.env, kwargs, policy_spec or recorded, info.policy_activation, info.policy_normalizer)
    if info.policy_fingerprint not in (policy.fingerprint, policy.file_sha256):
        env.close()
        stats = " or observation statistics (vecnormalize.pkl)" if policy.normalizer is not None or info.policy_info.get("normalizer") else ""
        raise XNeuronError(
            f"policy {policy.source} has other weights{stats} than the one {store.path} was made with; "
            f"pass {setting('policy')} with the original file or rerun rollout with {setting('force', True)}"
        )
    if info.attribute_names != list(env.attribute_names):
        env.close()
        raise XNeuronError(
            f"{store.path} was recorded with other attributes than {info.env} measures in this version "
            f"({len(info.attribute_names)} then, {len(env.attribute_names)} now); rerun rollout with {setting('force', True)}"
        )
    return env, policy
