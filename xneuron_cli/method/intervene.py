"""Step 2, ``intervene``: the causal effect of a one-step intervention on each neuron.

For each episode s, R moments t0 are drawn (seeded). At each t0 the simulator's exact state is restored
and, for each neuron n, the intervention i is added to h_n at t0 only; the env then runs on with the
unedited policy and ``delta[s, r, n, m] = sum_{t=t0}^{t0+w} (â_{n,m}^t - a_m^t)`` is recorded against the
rollout's own attributes. A zero intervention therefore gives exactly zero.
(episode, moment) pairs are the unit of work: each writes its own chunk and is marked done after it, so an
interrupted run resumes where it stopped.

On envs that support it (MuJoCo, metadrive-like) the N branches of a moment run in lockstep
(:func:`~xneuron_cli.sim.branching.branches`), which gives the same ``delta`` as one branch at a time bit for bit;
``Runtime(lockstep=False)`` keeps the one-branch path.
"""

from __future__ import annotations

from contextlib import closing

import json
from pathlib import Path

import numpy as np

from xneuron_cli.config import InterveneConfig, Target
from xneuron_cli.envs import Env
from xneuron_cli.envs.base import attribute_change
from xneuron_cli.errors import Interrupted, XNeuronError, setting, step_call
from xneuron_cli.method.effects import attribute_scale, effect, impact, target_vector
from xneuron_cli.method.screen import choose, quality, screen_moment
from xneuron_cli.policies import Policy
from xneuron_cli.sim.branching import Edit, Lanes, branch, branches
from xneuron_cli.sim.pair import open_from_store
from xneuron_cli.sim.snapshots import MomentSnapshots, moment_snapshot
from xneuron_cli.sim.units import Runtime, check_scheduler, current, keep_opened, open_cached, run_units
from xneuron_cli.store import Store
from xneuron_cli.store.records import INTERVENE, ROLLOUT, UNIT_STEPS, InterveneInfo, RolloutInfo
from xneuron_cli.store.steps import Step, run_step

#: The default intervention is this many times the mean |activation| of the rollout (the paper: "an order
#: of magnitude larger than activation values").
DEFAULT_MAGNITUDE_FACTOR = 10.0


def draw_moments(seed: int, episode: int, length: int, window: int, repeats: int) -> np.ndarray:
    """R sorted moments t0 in [0, length - 1 - window], distinct when the episode allows it."""
    valid = length - window
    rng = np.random.default_rng([seed, episode])
    return np.sort(rng.choice(valid, size=repeats, replace=repeats > valid)).astype(np.int64)


def default_magnitude(rollout: RolloutInfo) -> float:
    """The intervention i when none is given: ``DEFAULT_MAGNITUDE_FACTOR`` x the rollout's mean |activation|."""
    return DEFAULT_MAGNITUDE_FACTOR * rollout.mean_abs_activation


def intervene_moment(env: Env, policy: Policy, rollout, s: int, t0: int, magnitude: float, window: int, lockstep: bool = True,
                     snapshot: tuple | None = None, lanes: Lanes | None = None, neurons: list[int] | None = None,
                     directions: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """``delta[s, r]`` for one moment: the ``(K, M)`` window sums of attribute deviations, one branch per unit: the
    N neurons, or the rows of ``directions`` (K, N) (``method/directions.py``); ``neurons``: only those units, the
    other rows NaN (a screened run).

    ``snapshot`` is the moment's ``(state, obs)`` if the caller has it (else it is read or replayed)."""
    snapshot = snapshot if snapshot is not None else moment_snapshot(env, rollout, s, t0)
    baseline = rollout["attributes"][s, t0 : t0 + window + 1]
    n = policy.n_neurons
    k = n if directions is None else len(directions)
    rows = np.arange(k) if neurons is None else np.asarray(neurons, np.int64)
    delta = np.full((k, len(env.attribute_names)), np.nan)

    def offsets_of(units: np.ndarray) -> np.ndarray:
        if directions is not None:
            return (np.float32(magnitude) * directions[units]).astype(np.float32)
        offsets = np.zeros((len(units), n), np.float32)
        offsets[np.arange(len(units)), units] = magnitude
        return offsets

    if lockstep and env.lockstep:
        attributes = branches(env, policy, snapshot, Edit(offsets_of(rows)), window + 1, lanes).attributes
        delta[rows] = attribute_change(attributes, baseline, env.attribute_names).sum(axis=1)
        return delta
    for j in rows:
        attributes = branch(env, policy, snapshot, Edit(offsets_of(np.array([j]))[0]), window + 1).attributes
        delta[j] = attribute_change(attributes, baseline, env.attribute_names).sum(axis=0)
    return delta


def _moment(store_path: str, s: int, r: int) -> tuple:
    """What a unit at moment r of episode s works from, in any process: this process's run of the store, the env
    and policy, episode s (as the only episode, index 0), the moment t0 and its snapshot."""
    run = InterveneRun.current(store_path)
    made, info = run.rollout_info, run.info
    t0 = int(draw_moments(info.seed, s, int(run.lengths[s]), info.window, info.repeats)[r])
    env, pol = open_cached(made.env, made.env_kwargs, info.policy_path, made.policy_fingerprint, made.policy_activation,
                           made.policy_normalizer)  # fmt: skip
    episode = run.episode(s)
    return run, env, pol, episode, t0, run.snapshots.at(env, episode, 0, t0, (*run.key, s))


def intervene_unit(store_path: str, unit: tuple[int, int]) -> tuple[int, int]:
    """Intervene at moment r of episode s and write ``delta[s, r]`` and ``t0[s, r]`` (runs in any process)."""
    s, r = unit
    run, env, pol, episode, t0, snapshot = _moment(store_path, s, r)
    info = run.info
    run.delta[s, r] = intervene_moment(env, pol, episode, 0, t0, info.magnitude, info.window, info.lockstep, snapshot, run.lanes,
                                       info.branched, run.directions)  # fmt: skip
    run.t0[s, r] = t0
    Store.sync(run.delta, (s, r))
    Store.sync(run.t0, (s, r))
    return unit


def screen_unit(store_path: str, unit: tuple[int, int]) -> tuple[int, int]:
    """Screen moment r of episode s (``method/screen.py``) and write ``screen[s, r]`` (runs in any process)."""
    s, r = unit
    run, env, pol, episode, t0, snapshot = _moment(store_path, s, r)
    info = run.info
    baseline = episode["attributes"][0, t0 : t0 + info.window + 1]
    run.group["screen"][s, r] = screen_moment(env, pol, snapshot, baseline, info.magnitude, info.window, run.lanes)
    Store.sync(run.group["screen"], (s, r))
    return unit


class InterveneRun:
    """What the units of one intervene run share in a process: the configs and output arrays, the rollout's arrays of
    the latest episodes (an episode's moments run one after another), the latest replayed snapshot of each episode
    (the next, later moment replays from it), and the threads of lockstep lanes."""

    EPISODES_KEPT = 2
    NAMES = ("episode_seeds", "actions", "observations", "attributes", "states")

    def __init__(self, store_path: str) -> None:
        store = Store(store_path, create=False)
        self.rollout, group = store.root[ROLLOUT], store.root[INTERVENE]
        self.rollout_info, self.info = RolloutInfo.of(self.rollout), InterveneInfo.of(group)
        self.lengths = self.rollout["length"][:]
        self.group, self.delta, self.t0 = group, group["delta"], group["t0"]
        self.names = [n for n in self.NAMES if n in self.rollout]
        self.episodes: dict[int, dict[str, np.ndarray]] = {}
        self.key = (store_path, json.dumps(self.rollout_info.config, sort_keys=True))  # + the episode: a snapshot's key
        self.snapshots = MomentSnapshots()
        self.lanes = Lanes()
        units_step = store.units_step()
        self.directions = store.root[units_step]["directions"][...] if units_step else None

    @classmethod
    def current(cls, store_path: str) -> InterveneRun:
        """This process's run of the store, made anew when either group's metadata differs from when it was opened (a
        forced rerun, another config): the two ``zarr.json`` files, read whole, are its key."""
        key = (store_path, *(Path(store_path, g, "zarr.json").read_bytes() for g in (ROLLOUT, INTERVENE)))
        return current("intervene", key, lambda: cls(store_path))

    def episode(self, s: int) -> dict[str, np.ndarray]:
        if s not in self.episodes:
            if len(self.episodes) >= self.EPISODES_KEPT:
                self.episodes.pop(next(iter(self.episodes)))
            self.episodes[s] = {n: self.rollout[n][s : s + 1] for n in self.names}
        return self.episodes[s]


def intervene(store: Store, config: InterveneConfig | None = None, runtime: Runtime | None = None) -> InterveneInfo:
    """Fill ``store/intervene``. Returns its record, whose ``ran`` says ``"cached"``, ``"resumed"`` or ``"new"``.

    The work units are (episode, moment) pairs, run here, in ``runtime.workers`` local processes or on a Dask
    ``runtime.scheduler``; each writes its own chunks, so the arrays are the same bit for bit wherever they ran.
    ``runtime.lockstep`` is recorded in the group's attributes, not its config: both paths give the same deltas bit
    for bit, so a rerun with the other setting is a cache hit.

    ``config.screen`` = K screens first (``method/screen.py``): every moment's estimate of every neuron's delta
    (``screen``, its own units and ``screen_done``), then exact branches only for the neurons it keeps (the K it
    ranks highest by estimated I_n, ``config.screen_per_direction`` per attribute and sign, and
    ``config.screen_per_target`` for each of ``config.screen_targets``, the behaviours to be located later) and
    ``config.screen_check`` others drawn at random (``screen_kept``, ``screen_checked``); the other neurons'
    ``delta`` stays NaN. ``screen_quality`` says how the screen's ranking matched the exact one.
    """
    config, rt = config or InterveneConfig(), runtime or Runtime()
    window, repeats = config.window, config.repeats
    rollout = store.group(ROLLOUT)
    made = RolloutInfo.of(rollout)
    lengths = rollout["length"][:]
    if window >= made.steps:
        raise XNeuronError(f"{setting('window', window)} is not shorter than the episodes ({made.steps} steps); use a window below {made.steps}")
    usable = lengths > window
    if not usable.any():
        raise XNeuronError(f"every episode ends within {window} steps; use a smaller {setting('window')} or longer episodes")
    key, units_step = config.stored(), UNIT_STEPS[config.units]
    if units_step:
        if not store.has(units_step):
            raise XNeuronError(f"{store.path} has no {units_step} to intervene on; run the {units_step} step first "
                               f"(`{step_call(units_step, store=store.path)}`), or intervene on the neurons")  # fmt: skip
        if config.screen:
            raise XNeuronError(f"the screen works on neurons only; drop {setting('screen')} to intervene on {config.units}")
        key[units_step] = store.group(units_step).attrs["config"]  # another dictionary makes this intervention stale
    check_scheduler(rt.scheduler, rt.tls)
    env, pol = open_from_store(store, rt.policy)  # fail early on a moved or changed policy
    keep_opened(made.env, made.env_kwargs, pol, (env, pol))
    resolved = config.magnitude if config.magnitude is not None else default_magnitude(made)
    targets = [target_vector(Target(name=name, delta=delta), made.attribute_names, made.env) for name, delta in config.screen_targets.items()]

    def compute(group, status: str) -> dict:
        # units open the policy from here: the rollout's own path, or the policy given for a moved file
        if status == "new":
            group.attrs["lockstep"] = bool(rt.lockstep)
        group.attrs.update({"magnitude": float(resolved), "policy_path": pol.source})
        s_count, m = len(lengths), len(made.attribute_names)
        n = len(store.group(units_step).attrs["unit_names"]) if units_step else pol.n_neurons
        store.array(group, "delta", (s_count, repeats, n, m), (1, 1, n, m), "float64", np.nan)
        store.array(group, "t0", (s_count, repeats), (1, 1), "int64", -1)
        done = store.array(group, "done", (s_count, repeats), (1, 1), "bool", False)
        units = [(s, r) for s in range(s_count) if usable[s] for r in range(repeats)]
        extra = {}
        if config.screen:  # in the units interpret uses (``config.normalize``)
            scale = attribute_scale(rollout["attributes"][:], config.normalize)
            store.array(group, "screen", (s_count, repeats, n, m), (1, 1, n, m), "float64", np.nan)
            screened = store.array(group, "screen_done", (s_count, repeats), (1, 1), "bool", False)
            _run_units(store, screen_unit, units, screened, rt, "screen")
            if "screen_kept" not in group.attrs:  # chosen once: a resumed run branches the same neurons
                kept, checked = choose(effect(group["screen"][:] / scale), config.screen, config.screen_per_direction,
                                       config.screen_check, config.seed, np.array(targets).reshape(-1, m) / scale,
                                       config.screen_per_target)  # fmt: skip
                group.attrs.update({"screen_kept": kept.tolist(), "screen_checked": checked.tolist()})
        _run_units(store, intervene_unit, units, done, rt)
        if config.screen:
            extra["screen_quality"] = _screen_quality(group, scale, InterveneInfo.of(group))
        return {"magnitude": float(resolved), "episodes_used": int(usable.sum()), **extra}

    ran = run_step(store, Step(INTERVENE, key, compute, units=("done", 2)), rt.force)
    return InterveneInfo.read(store).as_ran(ran)


def _run_units(store: Store, fn, units: list[tuple[int, int]], done, rt: Runtime, phase: str | None = None) -> None:
    """Run ``fn`` on the ``units`` not yet ``done`` (here, in workers or on Dask), marking each done as it finishes."""
    finished = done[:]
    todo = [u for u in units if not finished[u]]
    if rt.on_start:
        rt.on_start(total=len(units), already=len(units) - len(todo))
    try:
        with closing(run_units(fn, str(store.path), todo, rt.workers, rt.scheduler, rt.tls)) as finished_units:
            for s, r in finished_units:  # closing: a Ctrl-C in this loop still stops the workers at once
                done[s, r] = True
                Store.sync(done, (s, r))
                if rt.progress:
                    rt.progress(1)
    except KeyboardInterrupt as exc:  # what is kept is what the store marks done (the signal may land between the two)
        what = "episode-moments" if phase is None else f"episode-moments of the {phase}"
        raise Interrupted(INTERVENE, int(np.count_nonzero(done[:])), len(units), what) from exc


def _screen_quality(group, scale: np.ndarray, info: InterveneInfo) -> dict:
    """The screen's estimated I_n against the exact one of the branched neurons (``method/screen.quality``)."""
    estimate = impact(effect(group["screen"][:] / scale))
    exact = np.full(len(estimate), np.nan)
    exact[info.branched] = impact(effect(group["delta"][:][:, :, info.branched] / scale))
    return quality(estimate, exact, np.asarray(info.screen_kept), np.asarray(info.screen_checked))
