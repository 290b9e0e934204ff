"""Screening: a cheap estimate of every neuron's one-step effect, so that ``intervene --screen K`` branches only the
neurons that matter (attribution patching's screen-then-patch, for a simulator; docs/method.md, "Screening").

At a moment t0 the intervention on neuron n changes the action at t0 by ``da_n = pi(obs; h + i e_n) - pi(obs)``,
computed for all N neurons at once, with no physics (``Policy.offset_actions``). What an action change at t0 does to the
attributes over the window is then linearised: ``S`` (M, A), the window sums of attribute deviations per unit of
action in each dimension, by central differences of 2A exact branches (the action pushed by +-eps_k at t0 only;
eps_k is the RMS of ``da[:, k]`` over the neurons, the scale the interventions act at). The screen of neuron n is
``S da_n``: 2A branches of the window instead of N. It is first order in the action change only; how good it is,
the store measures on the neurons branched exactly (``intervene``'s ``screen_quality``).
"""

from __future__ import annotations

import numpy as np

from xneuron_cli.config import LocateConfig, default
from xneuron_cli.envs import Env
from xneuron_cli.envs.base import attribute_change
from xneuron_cli.method.effects import distances, eq5_alpha, impact, preference, preference_factor, rank
from xneuron_cli.policies import Policy
from xneuron_cli.sim.branching import Edit, Lanes, branches

#: Eq. 5's beta as locate has it by default: the per-direction screen ranks as locate would.
DEFAULT_BETA = default(LocateConfig, "beta")
#: The smallest action push of the central differences, in action units (a dimension no neuron moves gets this one).
MIN_PUSH = 1e-3


def action_changes(policy: Policy, obs: np.ndarray, magnitude: float) -> np.ndarray:
    """``da`` (N, A): how the action at this observation changes when ``magnitude`` is added to each neuron alone
    (``Policy.offset_actions``: rank-one updates on a plain MLP; a screen needs no batch-1 rounding)."""
    edited = policy.offset_actions(obs, magnitude)
    return edited.astype(np.float64) - policy.act(np.asarray(obs, np.float32))[0].astype(np.float64)


def pushes(da: np.ndarray) -> np.ndarray:
    """eps_k (A,): the RMS action change of dimension k over the neurons, at least :data:`MIN_PUSH`."""
    return np.maximum(np.sqrt((da**2).mean(axis=0)), MIN_PUSH)


def action_sensitivity(env: Env, policy: Policy, snapshot: tuple, baseline: np.ndarray, window: int, eps: np.ndarray,
                       lanes: Lanes | None = None) -> np.ndarray:  # fmt: skip
    """``S`` (M, A): window sums of attribute deviations per unit of action in each dimension at t0, by central
    differences of the exact branches pushed by +-``eps``. ``baseline`` (w + 1, M): the unedited attributes."""
    a = len(eps)
    push = np.concatenate([np.diag(eps), -np.diag(eps)]).astype(np.float32)  # (2A, A): +eps_k, then -eps_k
    attributes = branches(env, policy, snapshot, Edit(action=push), window + 1, lanes).attributes
    change = attribute_change(attributes, baseline, env.attribute_names).sum(axis=1)  # (2A, M)
    return ((change[:a] - change[a:]) / (2 * eps[:, None])).T


def screen_moment(env: Env, policy: Policy, snapshot: tuple, baseline: np.ndarray, magnitude: float, window: int,
                  lanes: Lanes | None = None) -> np.ndarray:  # fmt: skip
    """The screen of one moment: the estimated ``delta`` (N, M) of every neuron, ``S da_n``."""
    da = action_changes(policy, snapshot[1], magnitude)
    sens = action_sensitivity(env, policy, snapshot, baseline, window, pushes(da), lanes)
    return da @ sens.T


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation (average ranks for ties); NaN for fewer than 3 points."""
    if len(x) < 3:
        return float("nan")
    rx, ry = _ranks(np.asarray(x, float)), _ranks(np.asarray(y, float))
    rx, ry = rx - rx.mean(), ry - ry.mean()
    denom = np.sqrt((rx**2).sum() * (ry**2).sum())
    return float((rx * ry).sum() / denom) if denom > 0 else float("nan")


def _ranks(values: np.ndarray) -> np.ndarray:
    """0-based ranks, each run of equal values given its mean rank."""
    order = np.argsort(values, kind="stable")
    ordered, ranks = values[order], np.empty(len(values))
    starts = np.r_[0, np.flatnonzero(np.diff(ordered)) + 1]
    for lo, hi in zip(starts, np.r_[starts[1:], len(values)]):
        ranks[order[lo:hi]] = (lo + hi - 1) / 2
    return ranks


def nearest(effect_nm: np.ndarray, targets: np.ndarray, count: int) -> np.ndarray:
    """For each target vector (rows of ``targets``, in the effects' units), the ``count`` neurons locate would rank
    first for it (Eq. 5 at locate's defaults, then the preference distance): sorted flat indices of their union."""
    if count <= 0 or not len(targets):
        return np.zeros(0, np.int64)
    imp, pref = impact(effect_nm), preference(effect_nm)
    pf, alpha = preference_factor(pref), eq5_alpha(imp, None)
    chosen = {int(n) for t in targets for n in rank(imp, pf, distances(pref, t), alpha, DEFAULT_BETA)[:count]}
    return np.array(sorted(chosen), np.int64)


def directions(m: int) -> np.ndarray:
    """The 2M targets that change one attribute alone, up then down: +-e_m."""
    return np.concatenate([np.eye(m), -np.eye(m)])


def choose(effect_nm: np.ndarray, top: int, per_direction: int, check: int, seed: int, targets: np.ndarray | None = None,
           per_target: int = 0) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The neurons to branch exactly, from the screen's estimated effects ``(N, M)``: the ``top`` with the largest
    estimated I_n (ties by index), the first ``per_direction`` :func:`nearest` each of the :func:`directions`, the
    first ``per_target`` nearest each of ``targets`` (rows, the effects' units), and ``check`` others drawn at random
    (seeded) to measure what the screen missed. Returns the kept and the checked, sorted."""
    n, m = effect_nm.shape
    by_impact = np.argsort(-impact(effect_nm), kind="stable")[:top]
    kept = np.union1d(by_impact, nearest(effect_nm, directions(m), per_direction))
    if targets is not None:
        kept = np.union1d(kept, nearest(effect_nm, targets, per_target))
    kept = kept.astype(np.int64)
    rest = np.setdiff1d(np.arange(n), kept)
    rng = np.random.default_rng([seed, 0x5C4EE7])
    sample = np.sort(rng.choice(rest, size=min(check, len(rest)), replace=False)) if len(rest) else np.zeros(0, int)
    return kept, sample.astype(np.int64)


def quality(screened_impact: np.ndarray, exact_impact: np.ndarray, kept: np.ndarray, sample: np.ndarray, top: int = 10) -> dict:
    """How good the screen was, measured on the neurons branched exactly (the kept top K and the random check sample).

    ``spearman``: rank correlation of estimated and exact I_n over them. ``missed``: the sampled neurons whose exact
    I_n is above the ``top``-th largest of the kept ones (each would be in the exact top ``top``);
    ``missed_estimate``: that rate over all N - K screened-out neurons; ``top_recall``: the share of the exact top
    ``top`` the kept neurons hold, ``top / (top + missed_estimate)`` (1 with no check sample to say otherwise)."""
    kept, sample = np.asarray(kept, np.int64), np.asarray(sample, np.int64)  # either may be empty (``--screen-check 0``)
    branched = np.concatenate([kept, sample])
    floor = np.sort(exact_impact[kept])[::-1][min(len(kept), top) - 1]
    missed = int((exact_impact[sample] > floor).sum())
    missed_estimate = missed / len(sample) * (len(exact_impact) - len(kept)) if len(sample) else 0.0
    return {
        "spearman": spearman(screened_impact[branched], exact_impact[branched]),
        "kept": int(len(kept)),
        "checked": int(len(sample)),
        "top": int(top),
        "missed": missed,
        "missed_estimate": float(missed_estimate),
        "top_recall": float(top / (top + missed_estimate)),
    }
