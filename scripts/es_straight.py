"""Evolution strategies on the mirror student's whole actor, for a start-up that goes straight on its own.

Run as PYTHONPATH=. .venv/bin/python scripts/es_straight.py [--generations G] [--resume] (docs/distill-notes.md).

Why: behaviour cloning and the anchored SAC fine-tunes kept the student's gait and its start-up turn; the planner
that straightens it (scripts/straight_startup.py) makes choices no smooth function of the state predicts. This
searches the policy itself, closed loop, on the very outcome: antithetic evolution strategies (Salimans et al.
2017) on every actor weight, each perturbation projected onto the mirror-equivariant weights (so every candidate
keeps the twins), scored by how near each episode's torso comes to the course's first checkpoint (8, 0) in world
coordinates (capped at 5 m; a fall scores the cap plus 2). That score alone is met by a walker that circles through
the point; ``--drift`` also charges each episode for its torso's turn (docs/distill-notes.md, "G and H"). All
candidates of a generation share its reset seeds (common random numbers); every generation draws new ones, none of
them the course's. The episodes run in lockstep (``step_many``) with the candidates' networks batched.

Every ``--check-every`` generations the centre is scored on ``--validation`` (40) fixed validation seeds (neither
the training seeds nor the course's) and saved; the best by validation is written to ``--out`` as an SB3 actor the
loaders read, and with ``--last`` the final centre too (40 seeds cannot rank walkers 0.05 apart: scripts/es_screen.py
can). With ``--ahead`` the training episodes (and the log's ``centre_reached``) are scored on goals along each
episode's own initial heading; validation stays on the world's x axis.

``--reset-noise S`` trains on episodes reset with Ant's ``reset_noise_scale`` S; at 1e-4 the start-up splits into
its two mirror-image branches, each about 15 deg off by step 30 (docs/distill-notes.md, "Two start-ups"), so every
episode scores one of them instead of a blur. Validation stays on the default 0.1.
"""

import argparse
import io
import json
import shutil
import signal
import zipfile
from pathlib import Path

import numpy as np
import torch

from xneuron_cli.envs import make_env
from xneuron_cli.envs.mujoco.ant_bodyframe import MIRROR_ACTION, MIRROR_OBSERVATION
from xneuron_cli.envs.mujoco.quaternion import yaw as quaternion_yaw
from xneuron_cli.method.rollout import episode_seed
from xneuron_cli.training.mirror import hidden_mirror, project

ENV, STUDENT = "gym:xneuron/AntBodyFrame-v0", "checkpoints/ant-mirror-distilled.zip"
KEYS = ("latent_pi.0", "latent_pi.2", "mu")
CAP = 5.0
OUT_BY = 200  # steps: the first checkpoint counts as reached on the way out (docs/distill-notes.md, "On the way out")


def load(path: str) -> list[np.ndarray]:
    """The actor's weights and biases (W0, b0, W1, b1, W2, b2) as float64 arrays."""
    state = torch.load(io.BytesIO(zipfile.ZipFile(path).read("policy.pth")), map_location="cpu")
    return [state[f"actor.{k}.{p}"].double().numpy() for k in KEYS for p in ("weight", "bias")]


def save(params: list[np.ndarray], path: str) -> None:
    """The student's zip with these actor weights (log-std head unchanged)."""
    tmp = Path(path).with_suffix(".tmp.zip")
    shutil.copy(STUDENT, tmp)
    src = zipfile.ZipFile(STUDENT)
    state = torch.load(io.BytesIO(src.read("policy.pth")), map_location="cpu")
    for i, (k, p) in enumerate((k, p) for k in KEYS for p in ("weight", "bias")):
        state[f"actor.{k}.{p}"] = torch.tensor(params[i], dtype=torch.float32)
    buf = io.BytesIO()
    torch.save(state, buf)
    with zipfile.ZipFile(tmp, "w") as out:
        for name in src.namelist():
            out.writestr(name, buf.getvalue() if name == "policy.pth" else src.read(name))
    tmp.replace(path)


def mirrors(obs_mirror, act_mirror, width: int = 256) -> list[tuple]:
    """(out, in) mirrors of each parameter (a bias has no in mirror)."""
    h = hidden_mirror(width)
    return [(h, obs_mirror), (h, None), (h, h), (h, None), (act_mirror, h), (act_mirror, None)]


def project_noise(noise: np.ndarray, out_m, in_m) -> np.ndarray:
    """Onto the equivariant subspace, as the trained actor's weights are (xneuron_cli.training.mirror.project)."""
    if in_m is None:
        return project(noise, np.asarray(out_m[0]), np.asarray(out_m[1]))
    return project(noise, np.asarray(out_m[0]), np.asarray(out_m[1]), np.asarray(in_m[0]), np.asarray(in_m[1]))


def act(params: list[np.ndarray], obs: np.ndarray) -> np.ndarray:
    """Deterministic actions of K candidates on their (K, S, 26) observations: tanh MLP, tanh-squashed mean."""
    w0, b0, w1, b1, w2, b2 = params
    h = np.tanh(np.einsum("kij,ksj->ksi", w0, obs) + b0[:, None])
    h = np.tanh(np.einsum("kij,ksj->ksi", w1, h) + b1[:, None])
    return np.tanh(np.einsum("kij,ksj->ksi", w2, h) + b2[:, None])


def score(env, candidates: list[list[np.ndarray]], seeds: list[int], steps: int, goals: tuple[float, ...] = (8.0,),
          drift: float = 0.0, window: int = 20,
          ahead: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """(K, S) scores (minus each episode's nearest approach to each goal (x, 0), capped, averaged over the goals; a
    fall 2 worse; with ``drift``, less ``drift`` times the mean |turn| of the torso's heading over each ``window``
    steps, in rad, so that a walk that veers after the first goal pays too), whether it came within 1.5 m of the
    first goal in the first ``OUT_BY`` steps (the course's first checkpoint, on the way out), and whether it fell.
    With ``ahead`` the goals lie along each episode's initial heading from its start instead of on the world's
    x axis: the reset's random yaw (sd 7 deg) is one the walker cannot see, so it only adds noise to the score."""
    k, s = len(candidates), len(seeds)
    first, starts = resets(env, seeds)
    points = np.tile(np.stack([_goals(start, goals, ahead) for start in starts]), (k, 1, 1))  # (K * S, goals, 2)
    stacked = [np.stack([c[i] for c in candidates]) for i in range(6)]
    env.restore_many([starts[j] for _ in range(k) for j in range(s)])
    obs = np.tile(np.stack(first), (k, 1, 1)).astype(np.float64)
    best = np.full((k * s, len(goals)), np.inf)
    alive = np.ones(k * s, bool)
    headings = np.full((k * s, steps + 1), np.nan) if drift else None  # only the turn term needs them
    if drift:
        headings[:, 0] = yaw(env._states[: k * s])
    out_by = best[:, 0].copy()
    for t in range(steps):
        rows = np.flatnonzero(alive)
        if not len(rows):
            break
        actions = act(stacked, obs).reshape(k * s, -1)
        o, done, _, _ = env.step_many(rows, actions[rows])
        flat = obs.reshape(k * s, -1)
        flat[rows] = o
        xy = env._states[rows, 1:3]
        best[rows] = np.minimum(best[rows], np.linalg.norm(xy[:, None] - points[rows], axis=2))
        if drift:
            headings[rows, t + 1] = yaw(env._states[rows])
        if t < OUT_BY:
            out_by = best[:, 0].copy()
        alive[rows[done]] = False
    out = -np.minimum(best, CAP).mean(axis=1)
    out[~alive] -= 2.0
    if drift:
        out -= drift * turns(headings, window)
    return out.reshape(k, s), (out_by < 1.5).reshape(k, s), (~alive).reshape(k, s)


def resets(env, seeds: list[int]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Each seed's first observation and its physics state right after the reset."""
    first, starts = [], []
    for seed in seeds:
        first.append(env.reset(seed))
        starts.append(env.snapshot())
    return first, starts


def _goals(state: np.ndarray, goals: tuple[float, ...], ahead: bool) -> np.ndarray:
    """(goals, 2) points: (x, 0) in the world, or x m along the torso's heading from where it stands (``ahead``)."""
    if not ahead:
        return np.array([[x, 0.0] for x in goals])
    h = yaw(state[None])[0]
    return state[1:3] + np.outer(goals, [np.cos(h), np.sin(h)])


def yaw(states: np.ndarray) -> np.ndarray:
    """The torso's heading (rad) from physics states (time, qpos ...): the free joint's quaternion is qpos[3:7]."""
    return quaternion_yaw(states[:, 4:8])


def turns(headings: np.ndarray, window: int) -> np.ndarray:
    """Per row, the mean |change of heading| (rad) over ``window`` steps, on the steps it lived (NaN after a fall)."""
    out = np.zeros(len(headings))
    for i, h in enumerate(headings):
        h = np.unwrap(h[~np.isnan(h)])
        if len(h) > window:
            out[i] = np.abs(h[window:] - h[:-window]).mean()
    return out


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--generations", type=int, default=100)
    p.add_argument("--pairs", type=int, default=16)
    p.add_argument("--seeds", type=int, default=16)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--sigma", type=float, default=0.02, help="noise, relative to each parameter's RMS")
    p.add_argument("--lr", type=float, default=0.002, help="Adam step, relative to each parameter's RMS")
    p.add_argument("--check-every", type=int, default=5)
    p.add_argument("--validation", type=int, default=40, help="validation episodes (40 cannot tell 0.6 from 0.65)")
    p.add_argument("--out", default="runs/ant-mirror-es.zip")
    p.add_argument("--state", default="runs/checkpoints/ant-mirror-es.npz")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--last", default=None, help="also write the centre at the last generation run here (an SB3 zip)")
    p.add_argument("--init", default=STUDENT, help="the actor to start from (an earlier run's saved zip: a fresh Adam)")
    p.add_argument("--drift", type=float, default=0.0, help="weight of the heading's mean |turn| over --window steps (rad)")
    p.add_argument("--window", type=int, default=20)
    p.add_argument("--only", default="0,1,2,3,4,5",
                   help="which of W0, b0, W1, b1, W2, b2 (0-5) to search, e.g. 4,5 for the output layer alone")
    p.add_argument("--reset-noise", type=float, default=None,
                   help="Ant's reset_noise_scale for the training episodes (validation keeps the default 0.1)")
    p.add_argument("--ahead", action="store_true",
                   help="score training episodes on goals along each one's initial heading (validation: the world's)")
    p.add_argument("--goals", default="8", help="x of the points on the line y = 0 an episode is scored on, e.g. 8,16")
    a = p.parse_args()
    goals = tuple(float(x) for x in a.goals.split(","))
    only = {int(i) for i in a.only.split(",")}
    env = make_env(ENV, {})
    train_env = env if a.reset_noise is None else make_env(ENV, {"reset_noise_scale": a.reset_noise})
    maps = mirrors(MIRROR_OBSERVATION, MIRROR_ACTION)
    theta = load(a.init)
    rms = [float(np.sqrt(np.mean(t**2))) for t in theta]
    m = [np.zeros_like(t) for t in theta]
    v = [np.zeros_like(t) for t in theta]
    start, best_val, best_reached = 0, -np.inf, -1
    if a.resume and Path(a.state).exists():
        z = np.load(a.state)
        theta = [z[f"t{i}"] for i in range(6)]
        m, v = [z[f"m{i}"] for i in range(6)], [z[f"v{i}"] for i in range(6)]
        start, best_val = int(z["generation"]), float(z["best_val"])
        best_reached = int(z["best_reached"]) if "best_reached" in z else -1
    validation = [episode_seed(424242, e) for e in range(a.validation)]
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    if start == 0:
        val, reached, fell = score(env, [theta], validation, a.steps, goals, a.drift, a.window)
        print(json.dumps({"generation": 0, "validation": round(float(val.mean()), 3),
                          "validation_reached": int(reached.sum()), "validation_falls": int(fell.sum())}), flush=True)
    for g in range(start, a.generations):
        gen_rng = np.random.default_rng([7, g])  # a generation's noise from its number: a resume draws the same
        noise = [[project_noise(gen_rng.standard_normal(t.shape), *maps[i]) * a.sigma * rms[i] * (i in only)
                  for i, t in enumerate(theta)] for _ in range(a.pairs)]  # fmt: skip
        cands = [theta]
        for e in noise:
            cands += [[t + d for t, d in zip(theta, e)], [t - d for t, d in zip(theta, e)]]
        seeds = [episode_seed(1000 + g, j) for j in range(a.seeds)]
        scores, hits, _ = score(train_env, cands, seeds, a.steps, goals, a.drift, a.window, a.ahead)
        fit = scores.mean(axis=1)
        ranks = np.empty(len(fit) - 1)
        ranks[np.argsort(fit[1:])] = np.linspace(-0.5, 0.5, len(fit) - 1)
        plus, minus = ranks[0::2], ranks[1::2]
        for i in sorted(only):
            grad = sum((pl - mi) * e[i] for pl, mi, e in zip(plus, minus, noise)) / (a.pairs * a.sigma * rms[i])
            m[i] = 0.9 * m[i] + 0.1 * grad
            v[i] = 0.999 * v[i] + 0.001 * grad**2
            mh, vh = m[i] / (1 - 0.9 ** (g + 1)), v[i] / (1 - 0.999 ** (g + 1))
            theta[i] = theta[i] + a.lr * rms[i] * project_noise(mh / (np.sqrt(vh) + 1e-8), *maps[i])
        line = {"generation": g + 1, "centre": round(float(fit[0]), 3), "centre_reached": int(hits[0].sum()),
                "mean": round(float(fit[1:].mean()), 3), "best": round(float(fit[1:].max()), 3)}  # fmt: skip
        if (g + 1) % a.check_every == 0 or stop["now"] or g + 1 == a.generations:
            val, reached, fell = score(env, [theta], validation, a.steps, goals, a.drift, a.window)
            line.update(validation=round(float(val.mean()), 3), validation_reached=int(reached.sum()),
                        validation_falls=int(fell.sum()))  # fmt: skip
            if val.mean() > best_val:
                best_val = float(val.mean())
                save(theta, a.out)
                line["saved"] = a.out
            if reached.sum() > best_reached:  # the target counts episodes that reach, so keep that best too
                best_reached = int(reached.sum())
                save(theta, a.out.replace(".zip", "-reached.zip"))
                line["saved_reached"] = best_reached
            Path(a.state).parent.mkdir(parents=True, exist_ok=True)
            np.savez(a.state, generation=g + 1, best_val=best_val, best_reached=best_reached, **{f"t{i}": t for i, t in enumerate(theta)},
                     **{f"m{i}": x for i, x in enumerate(m)}, **{f"v{i}": x for i, x in enumerate(v)})  # fmt: skip
        if a.last and g + 1 == a.generations:
            save(theta, a.last)
            line["last"] = a.last
        print(json.dumps(line), flush=True)
        if stop["now"]:
            print(json.dumps({"interrupted_at": g + 1}), flush=True)
            break


if __name__ == "__main__":
    main()
