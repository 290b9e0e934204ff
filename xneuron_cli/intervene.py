"""Step 2, ``intervene``: the causal effect of a one-step intervention on each neuron.

For each episode s, R moments t0 are drawn (seeded). At each t0 the simulator's exact state is restored
and, for each neuron n, the intervention i is added to h_n at t0 only; the env then runs on with the
unedited policy and ``delta[s, r, n, m] = sum_{t=t0}^{t0+w} (â_{n,m}^t - a_m^t)`` is recorded against the
rollout's own attributes. A zero intervention therefore gives exactly zero.
(episode, moment) pairs are the unit of work: each writes its own chunk and is marked done after it, so an
interrupted run resumes where it stopped.

On envs that support it (MuJoCo, metadrive-like) the N branches of a moment run in lockstep: one batched
policy forward per step for all of them, the simulator stepping them together. The forward runs ``by_row``
(each row what a batch-1 call gives: a plain batched matmul rounds differently in the last bits, which a
branch's contacts can amplify far beyond any useful tolerance), so lockstep gives the same ``delta`` as the
one-branch path bit for bit. ``lockstep=False`` keeps the one-branch path.
"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from xneuron_cli.config import InterveneConfig, validated
from xneuron_cli.envs import Env
from xneuron_cli.envs.base import attribute_change
from xneuron_cli.errors import XNeuronError
from xneuron_cli.parallel import check_scheduler, keep_opened, open_cached, run_units
from xneuron_cli.policies import Policy
from xneuron_cli.session import Progress, open_from_store, recorded_snapshot, replay
from xneuron_cli.store import Store

#: The default intervention is this many times the mean |activation| of the rollout (the paper: "an order
#: of magnitude larger than activation values").
DEFAULT_MAGNITUDE_FACTOR = 10.0


def draw_moments(seed: int, episode: int, length: int, window: int, repeats: int) -> np.ndarray:
    """R sorted moments t0 in [0, length - 1 - window], distinct when the episode allows it."""
    valid = length - window
    rng = np.random.default_rng([seed, episode])
    return np.sort(rng.choice(valid, size=repeats, replace=repeats > valid)).astype(np.int64)


def branch(
    env: Env,
    policy: Policy,
    snapshot: tuple,
    offset: np.ndarray | None,
    steps: int,
    every_step: bool,
    edit_steps: int | None = None,
    overwrite: np.ndarray | None = None,
    failed: np.ndarray | None = None,
) -> tuple[np.ndarray, bool]:
    """Restore ``snapshot`` and run ``steps`` steps with ``offset`` added at the first step (or every step).

    With ``edit_steps``, the edit is on for the first ``edit_steps`` steps only and the policy runs
    unedited after them (an edit's after-context). ``overwrite`` (N,) replaces the activations where it is
    not NaN while the edit is on (Policy Dissection's edit). ``failed`` (steps,), if given, is filled with
    the env's per-step failure flag. Returns the attributes ``(steps, M)`` and whether the env ended the
    episode; after it ends, its last attributes (and failure flag) are held (an agent that crashed stays
    where it crashed).
    """
    state, obs = snapshot
    env.restore(state)
    out = np.empty((steps, len(env.attribute_names)))
    for k in range(steps):
        on = (k == 0 or every_step) and (edit_steps is None or k < edit_steps)
        action, _ = policy.act(obs, offset if on else None, overwrite if on else None)
        obs, _, done, info = env.step(action)
        out[k] = env.attributes()
        if failed is not None:
            failed[k] = env.failed(info)
        if done:
            out[k + 1 :] = out[k]
            if failed is not None:
                failed[k + 1 :] = failed[k]
            return out, True
    return out, False


def branches(
    env: Env,
    policy: Policy,
    snapshots: tuple | list[tuple],
    offsets: np.ndarray | None,
    steps: int,
    edit_steps: int = 1,
    overwrite: np.ndarray | None = None,
    failed: np.ndarray | None = None,
    ended: np.ndarray | None = None,
) -> np.ndarray:
    """Many branches at once: the attributes ``(B, steps, M)``, each row what ``branch`` gives for it alone.

    Row b starts from ``snapshots[b]`` (or every row from one ``(state, obs)``), and its edit, ``offsets[b]``
    added and ``overwrite[b]`` written where not NaN (either may be None), is on for the first ``edit_steps``
    steps (1: an intervention; ``steps``: an edit held throughout). ``failed`` ``(B, steps)``, if given, gets
    each step's failure flag, and ``ended`` ``(B,)`` whether the env ended the branch. All branches step together: one policy forward for the live ones per step,
    ``env.step_many`` for the physics; a branch whose env ended holds its last attributes (and failure
    flag), as in ``branch``. Each row is bit for bit what ``branch`` gives for it alone. Where the env steps
    its branches with the GIL released (``env.lanes`` > 1), the branches are split into that many lanes run
    in threads, so that one lane's forward and observations overlap another lane's physics.
    """
    count = len(offsets) if offsets is not None else len(overwrite)
    if isinstance(snapshots, tuple):
        snapshots = [snapshots] * count
    env.restore_many([state for state, _ in snapshots])
    obs = np.stack([o for _, o in snapshots])
    out = np.empty((count, steps, len(env.attribute_names)))
    flags = np.zeros((count, steps), bool) if failed is None else failed
    edit = (offsets, overwrite, edit_steps, np.zeros(count, bool) if ended is None else ended)
    lanes = min(env.lanes, count)
    if lanes == 1:
        _lockstep(env, policy, obs, edit, np.arange(count), out, flags)
        return out
    global _LANES
    if _LANES is None or _LANES._max_workers < lanes:
        _LANES = ThreadPoolExecutor(lanes, thread_name_prefix="xneuron-lane")
    list(_LANES.map(lambda rows: _lockstep(env, policy, obs, edit, rows, out, flags), np.array_split(np.arange(count), lanes)))
    return out


_LANES: ThreadPoolExecutor | None = None


def _lockstep(env: Env, policy: Policy, obs: np.ndarray, edit: tuple, rows: np.ndarray, out: np.ndarray, failed: np.ndarray) -> None:
    """Branches ``rows`` of ``env`` (restored) into ``out[rows]`` and ``failed[rows]``; ``edit`` is
    ``(offsets, overwrite, edit_steps, ended)`` for all rows."""
    offsets, overwrite, edit_steps, was_ended = edit
    observations = obs[rows].copy()
    live = np.arange(len(rows))
    for k in range(out.shape[1]):
        on = k < edit_steps
        add = offsets[rows[live]] if on and offsets is not None else None
        write = overwrite[rows[live]] if on and overwrite is not None else None
        actions, _ = policy.act(observations[live], add, write, by_row=True)
        observations[live], done, out[rows[live], k], failed[rows[live], k] = env.step_many(rows[live], actions)
        ended = rows[live[done]]
        was_ended[ended] = True
        out[ended, k + 1 :] = out[ended, k : k + 1]
        failed[ended, k + 1 :] = failed[ended, k : k + 1]
        live = live[~done]
        if not live.size:
            break


#: Per process: the latest moment snapshot of each (store, rollout config, episode), so the next (later)
#: moment of that episode replays from it rather than from reset (moments are sorted and run in order).
_LATEST: dict[tuple, tuple[int, tuple]] = {}
LATEST_KEPT = 64


def moment_snapshot(env: Env, rollout, s: int, t0: int, key: tuple | None = None) -> tuple:
    """``(state, obs)`` at step ``t0`` of episode ``s``: the recorded state where the rollout has one, else
    replayed from ``key``'s latest earlier snapshot if any, else from reset."""
    recorded = recorded_snapshot(rollout, s, t0)
    if recorded is not None:
        return recorded
    seed = int(rollout["episode_seeds"][s])
    start = _LATEST.get(key) if key else None
    if start is not None and start[0] > t0:
        start = None
    snapshot = replay(env, seed, rollout["actions"][s], rollout["observations"][s], t0, {t0}, start)[t0]
    if key:
        _LATEST.pop(key, None)
        _LATEST[key] = (t0, snapshot)
        if len(_LATEST) > LATEST_KEPT:  # a long-lived worker (Dask) sees many stores: drop the oldest
            _LATEST.pop(next(iter(_LATEST)))
    return snapshot


def intervene_moment(
    env: Env, policy: Policy, rollout, s: int, t0: int, magnitude: float, window: int, lockstep: bool = True, key: tuple | None = None
) -> np.ndarray:
    """``delta[s, r]`` for one moment: the ``(N, M)`` window sums of attribute deviations, one branch per neuron."""
    snapshot = moment_snapshot(env, rollout, s, t0, key)
    baseline = rollout["attributes"][s, t0 : t0 + window + 1]
    n = policy.n_neurons
    if lockstep and env.lockstep:
        offsets = np.zeros((n, n), np.float32)
        np.fill_diagonal(offsets, magnitude)
        return attribute_change(branches(env, policy, snapshot, offsets, window + 1), baseline, env.attribute_names).sum(axis=1)
    delta = np.empty((n, len(env.attribute_names)))
    offset = np.zeros(n, np.float32)
    for j in range(n):
        offset[j] = magnitude
        attributes_nm, _ = branch(env, policy, snapshot, offset, window + 1, every_step=False)
        delta[j] = attribute_change(attributes_nm, baseline, env.attribute_names).sum(axis=0)
        offset[j] = 0.0
    return delta


def intervene_unit(store_path: str, unit: tuple[int, int]) -> tuple[int, int]:
    """Intervene at moment r of episode s and write ``delta[s, r]`` and ``t0[s, r]`` (runs in any process)."""
    s, r = unit
    run = _run(store_path)
    config = run.config
    t0 = int(draw_moments(config["seed"], s, int(run.lengths[s]), config["window"], config["repeats"])[r])
    env, pol = open_cached(run.made["env"], run.made["env_kwargs"], run.policy_path, run.made["policy_fingerprint"],
                           run.rollout.attrs.get("policy_activation"))  # fmt: skip
    episode = run.episode(s)  # episode s as the only episode (index 0)
    run.delta[s, r] = intervene_moment(env, pol, episode, 0, t0, run.magnitude, config["window"], run.lockstep, (*run.key, s))
    run.t0[s, r] = t0
    Store.sync(run.delta, (s, r))
    Store.sync(run.t0, (s, r))
    return unit


class _Run:
    """What the units of one intervene run read from its store, opened once per process: the configs, the
    output arrays, and the rollout's arrays of the latest episodes (an episode's moments run one after another)."""

    EPISODES_KEPT = 2
    NAMES = ("episode_seeds", "actions", "observations", "attributes", "states")

    def __init__(self, store_path: str) -> None:
        store = Store(store_path, create=False)
        self.rollout, group = store.root["rollout"], store.root["intervene"]
        self.config, self.made = group.attrs["config"], self.rollout.attrs["config"]
        self.lengths = self.rollout["length"][:]
        self.policy_path, self.magnitude = group.attrs["policy_path"], group.attrs["magnitude"]
        self.lockstep = group.attrs.get("lockstep", True)  # either way the same delta, bit for bit
        self.delta, self.t0 = group["delta"], group["t0"]
        self.names = [n for n in self.NAMES if n in self.rollout]
        self.episodes: dict[int, dict[str, np.ndarray]] = {}
        self.key = (store_path, json.dumps(self.made, sort_keys=True))  # + the episode: its key in _LATEST

    def episode(self, s: int) -> dict[str, np.ndarray]:
        if s not in self.episodes:
            if len(self.episodes) >= self.EPISODES_KEPT:
                self.episodes.pop(next(iter(self.episodes)))
            self.episodes[s] = {n: self.rollout[n][s : s + 1] for n in self.names}
        return self.episodes[s]


_RUNS: dict[tuple, _Run] = {}


def _run(store_path: str) -> _Run:
    """This process's ``_Run`` of the store, reopened when either group's metadata differs from when it was
    opened (a forced rerun, another config): the two ``zarr.json`` files, read whole, are its key."""
    key = (store_path, *(Path(store_path, g, "zarr.json").read_bytes() for g in ("rollout", "intervene")))
    if key not in _RUNS:
        _RUNS.clear()
        _RUNS[key] = _Run(store_path)
    return _RUNS[key]


def intervene(
    store: Store,
    magnitude: float | None = None,
    window: int = 1,
    repeats: int = 4,
    seed: int = 0,
    force: bool = False,
    policy: str | None = None,
    progress: Progress | None = None,
    on_start=None,
    workers: int = 1,
    scheduler: str | None = None,
    normalize: str = "none",
    lockstep: bool = True,
    tls: dict[str, str] | None = None,
) -> str:
    """Fill ``store/intervene``. Returns ``"cached"``, ``"resumed"`` or ``"new"``.

    The work units are (episode, moment) pairs, run here, in ``workers`` local processes or on a Dask
    ``scheduler``; each writes its own chunks, so the arrays are the same bit for bit wherever they ran.
    ``lockstep=False`` runs one branch at a time. It is recorded in the group's attributes, not its config:
    both paths give the same deltas bit for bit, so a rerun with the other setting is a cache hit.
    """
    config = validated(InterveneConfig, magnitude=magnitude, window=window, repeats=repeats, seed=seed, normalize=normalize)
    rollout = store.group("rollout")
    lengths = rollout["length"][:]
    steps = rollout.attrs["config"]["steps"]
    if window >= steps:
        raise XNeuronError(f"--window {window} is not shorter than the episodes ({steps} steps); use a window below {steps}")
    usable = lengths > window
    if not usable.any():
        raise XNeuronError(f"every episode ends within {window} steps; use a smaller --window or longer episodes")
    check_scheduler(scheduler, tls)
    env, pol = open_from_store(store, policy)  # fail early on a moved or changed policy
    made = rollout.attrs["config"]
    keep_opened(made["env"], made["env_kwargs"], pol, (env, pol))
    with store.writing("intervene"):
        group, status = store.begin("intervene", config.model_dump(), force, units=("done", 2))
        if status == "cached":
            return status
        resolved = magnitude if magnitude is not None else DEFAULT_MAGNITUDE_FACTOR * rollout.attrs["mean_abs_activation"]
        # units open the policy from here: the rollout's own path, or the --policy given for a moved file
        if status == "new":
            group.attrs["lockstep"] = bool(lockstep)
        group.attrs.update({"magnitude": float(resolved), "policy_path": pol.source})
        s_count, n, m = len(lengths), pol.n_neurons, len(rollout.attrs["attribute_names"])
        store.array(group, "delta", (s_count, repeats, n, m), (1, 1, n, m), "float64", np.nan)
        store.array(group, "t0", (s_count, repeats), (1, 1), "int64", -1)
        done = store.array(group, "done", (s_count, repeats), (1, 1), "bool", False)
        finished = done[:]
        units = [(s, r) for s in range(s_count) if usable[s] for r in range(repeats)]
        todo = [u for u in units if not finished[u]]
        if on_start:
            on_start(total=len(units), already=len(units) - len(todo))
        for s, r in run_units(intervene_unit, str(store.path), todo, workers, scheduler, tls):
            done[s, r] = True
            Store.sync(done, (s, r))
            if progress:
                progress(1)
        store.complete("intervene", magnitude=float(resolved), episodes_used=int(usable.sum()))
    return "resumed" if status == "resume" else "new"
