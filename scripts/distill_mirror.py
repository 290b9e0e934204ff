"""Distil the bundled ``ant-bodyframe`` walker into a mirror-equivariant SAC actor by DAgger-style behaviour cloning.

Round 0 rolls out the teacher; every later round rolls out the current student and labels the states it visits
with the teacher's deterministic action. After each round the student's deterministic action (the tanh-squashed
mean of the tied actor, ``training/mirror.py``) is fitted by MSE to the teacher's on all the data gathered so far.
The student is equivariant, so fitting (o, a) fits (M o, M a) too: no mirrored copies are needed in the data.

    PYTHONPATH=. .venv/bin/python scripts/distill_mirror.py --rounds 3 --steps-per-round 20000 --epochs 30 \\
        --out runs/ant-mirror-distilled.zip
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torch.nn.utils import parametrize

import xneuron_cli.envs  # noqa: F401  (registers xneuron/AntBodyFrame-v0)
from xneuron_cli.envs.mujoco.ant_bodyframe import MIRROR_ACTION, MIRROR_OBSERVATION
from xneuron_cli.policies import load_policy
from xneuron_cli.training.locomotion import build_model, save_actor
from xneuron_cli.training.mirror import apply

ENV = "gym:xneuron/AntBodyFrame-v0"


def rollout(env, act, steps: int, seed: int, noise: float, rng: np.random.Generator,
            times: list | None = None) -> tuple[np.ndarray, dict]:
    """``steps`` observations visited by ``act`` (plus Gaussian action noise ``noise``), episodes reset as they end;
    each observation's step within its episode is appended to ``times`` if given."""
    observations, returns, lengths, falls = [], [], [], 0
    obs, _ = env.reset(seed=seed)
    total, length = 0.0, 0
    while len(observations) < steps:
        observations.append(obs)
        if times is not None:
            times.append(length)
        action = np.clip(act(obs) + noise * rng.standard_normal(8), -1, 1)
        obs, reward, terminated, truncated, _ = env.step(action)
        total, length = total + reward, length + 1
        if terminated or truncated:
            returns.append(total), lengths.append(length)
            falls += int(terminated)
            seed += 1
            (obs, _), total, length = env.reset(seed=seed), 0.0, 0
    stats = {"episodes_ended": len(returns), "falls": falls, "mean_return": float(np.mean(returns)) if returns else None,
             "mean_length": float(np.mean(lengths)) if lengths else None}  # fmt: skip
    return np.asarray(observations, np.float32), stats


def fit(actor, obs: np.ndarray, target: np.ndarray, epochs: int, optimiser, batch: int = 256) -> float:
    """Epochs of MSE between the actor's deterministic action and the teacher's; the last epoch's mean loss."""
    x, y = torch.as_tensor(obs), torch.as_tensor(target)
    for _ in range(epochs):
        order, losses = torch.randperm(len(x)), []
        for start in range(0, len(x), batch):
            index = order[start:start + batch]
            loss = torch.mean((actor(x[index], deterministic=True) - y[index]) ** 2)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            losses.append(loss.item())
    return float(np.mean(losses))


def nearest_chirality(obs: np.ndarray, reference: np.ndarray, chunk: int = 2048) -> np.ndarray:
    """Each state, or its mirror image, whichever lies nearer (standardised Euclidean, nearest neighbour) to the
    teacher's own states ``reference``: the teacher walks one chirality, and its action on a mirrored state (which
    it never visits) is not the mirrored action, so a state is labelled in the teacher's chirality."""
    scale = torch.as_tensor(reference.std(0) + 1e-6)
    ref = torch.as_tensor(reference) / scale
    out = []
    for start in range(0, len(obs), chunk):
        x = obs[start:start + chunk]
        seen, mirrored = (torch.cdist(torch.as_tensor(v) / scale, ref).min(1).values for v in (x, apply(MIRROR_OBSERVATION, x)))
        out.append(np.where((mirrored < seen).numpy()[:, None], apply(MIRROR_OBSERVATION, x), x))
    return np.concatenate(out)


def startups(env, act, episodes: int, steps: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The first ``steps`` observations of ``episodes`` episodes of ``act`` from fresh resets, (episodes, steps, 26),
    and the bearing (deg, from the x axis) of the torso's displacement from its start at step ``steps // 2`` and at
    step ``steps``; an episode that ends early has bearings NaN."""
    out, half, full = [], [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        start, observations, xy = env.unwrapped.data.qpos[0:2].copy(), [], []
        for _ in range(steps):
            observations.append(obs)
            obs, _, terminated, truncated, info = env.step(act(obs))
            xy.append((info["x_position"], info["y_position"]))
            if terminated or truncated:
                break
        if len(observations) < steps:
            half.append(np.nan), full.append(np.nan)
            continue
        (dx, dy), (ex, ey) = np.asarray(xy[steps // 2 - 1]) - start, np.asarray(xy[-1]) - start
        out.append(np.asarray(observations, np.float32))
        half.append(np.degrees(np.arctan2(dy, dx))), full.append(np.degrees(np.arctan2(ey, ex)))
    return np.asarray(out), np.asarray(half), np.asarray(full)


def nearest_index(obs: np.ndarray, reference: np.ndarray, scale: np.ndarray, chunk: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """Per state: o or M o, whichever is nearer ``reference`` (standardised by ``scale``), and its neighbour's index."""
    s, ref = torch.as_tensor(scale), torch.as_tensor(reference) / torch.as_tensor(scale)
    states, index = [], []
    for start in range(0, len(obs), chunk):
        x = obs[start:start + chunk]
        mx = apply(MIRROR_OBSERVATION, x)
        (d0, i0), (d1, i1) = (torch.cdist(torch.as_tensor(v) / s, ref).min(1) for v in (x, mx))
        flip = (d1 < d0).numpy()
        states.append(np.where(flip[:, None], mx, x)), index.append(np.where(flip, i1.numpy(), i0.numpy()))
    return np.concatenate(states), np.concatenate(index)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3, help="DAgger rounds; round 0 is the teacher's rollout")
    parser.add_argument("--steps-per-round", type=int, default=20_000)
    parser.add_argument("--epochs", type=int, default=30, help="epochs over all data gathered so far, each round")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise", type=float, default=0.0, help="std of Gaussian noise on the teacher's executed actions")
    parser.add_argument("--label", choices=("plain", "nearest"), default="nearest",
                        help="plain: teacher(o) on every state o; nearest: o or M o, whichever is nearer the teacher's states")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--straight-startup", type=float, default=None, metavar="DEG",
                        help="imitate only straight teacher start-ups: of --startup-episodes teacher start-ups, those "
                             "whose displacement bearing stays within DEG at steps --startup-steps/2 and --startup-steps "
                             "replace round 0's start-up states (the first --startup-steps of each episode); later "
                             "rounds keep a student start-up state only if its nearest teacher start-up state (either "
                             "chirality) is a straight one (needs --label nearest)")
    parser.add_argument("--symmetric-startup", action="store_true",
                        help="label start-up states (the first --startup-steps of each episode, every round) with the "
                             "mirror-averaged teacher (t(o) + M t(M o)) / 2 instead")
    parser.add_argument("--startup-episodes", type=int, default=150)
    parser.add_argument("--startup-steps", type=int, default=100)
    parser.add_argument("--out", type=Path, default=Path("runs/ant-mirror-distilled.zip"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)

    teacher = load_policy("ant-bodyframe", -np.ones(8), np.ones(8))
    model = build_model("sac", ENV, {}, args.seed, args.steps_per_round, mirror=True)
    actor = model.policy.actor  # the tied (mirror-equivariant) actor; only it is trained
    optimiser = torch.optim.Adam(actor.parameters(), lr=args.lr)
    env = gym.make("xneuron/AntBodyFrame-v0")

    def student(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad(), parametrize.cached():
            return actor(torch.as_tensor(obs, dtype=torch.float32)[None], deterministic=True)[0].numpy()

    data_obs, data_act = np.zeros((0, 26), np.float32), np.zeros((0, 8), np.float32)
    teacher_obs = data_obs
    straight = args.straight_startup is not None
    if straight:
        start = time.perf_counter()
        ups, half, full = startups(env, lambda o: teacher.act(o)[0], args.startup_episodes, args.startup_steps,
                                   10_000_000 * (args.seed + 1))
        ended = np.isnan(half)
        half, full = half[~ended], full[~ended]
        keep = (np.abs(half) <= args.straight_startup) & (np.abs(full) <= args.straight_startup)
        print(f"start-ups: {args.startup_episodes} episodes, {int(ended.sum())} ended early, {int(keep.sum())} within "
              f"{args.straight_startup} deg; |bearing| at step {args.startup_steps} percentiles 10/25/50/75/90: "
              f"{np.round(np.percentile(np.abs(full), [10, 25, 50, 75, 90]), 1).tolist()} "
              f"({time.perf_counter() - start:.0f}s)", flush=True)  # fmt: skip
        startup_ref = ups.reshape(-1, 26)  # every teacher start-up state, straight or not
        startup_straight = np.repeat(keep, args.startup_steps)
    for round_ in range(args.rounds):
        start = time.perf_counter()
        act, noise = (lambda o: teacher.act(o)[0], args.noise) if round_ == 0 else (student, 0.0)
        times: list = []
        obs, stats = rollout(env, act, args.steps_per_round, 100_000 * (args.seed + 1) + 1000 * round_, noise, rng, times)
        early = np.asarray(times) < args.startup_steps
        if round_ == 0:
            if straight:  # the teacher's start-ups replaced by its straight ones only
                obs = np.concatenate([obs[~early], startup_ref[startup_straight]])
                stats["startup_states"] = int(startup_straight.sum())
            teacher_obs = obs  # the teacher's own states: the chirality every later state is labelled in
        elif args.label == "nearest":
            canonical = nearest_chirality(obs, teacher_obs)
            stats["mirrored_fraction"] = round(float(np.mean(np.any(canonical != obs, axis=1))), 3)
            obs = canonical
            if straight:  # student start-up states kept only where the nearest teacher start-up state is straight
                chosen, index = nearest_index(obs[early], startup_ref, teacher_obs.std(0) + 1e-6)
                obs[early] = chosen  # the chirality nearest the teacher's start-ups
                mask = ~early
                mask[early] = startup_straight[index]
                obs = obs[mask]
                stats["startup_kept"] = f"{int(mask[early].sum())}/{int(early.sum())}"
        labels = teacher.act(obs)[0]  # the teacher's deterministic action on every (possibly mirrored) visited state
        if args.symmetric_startup:
            if straight and round_ == 0:
                early = np.concatenate([early[~early], np.ones(int(startup_straight.sum()), bool)])
            elif straight:
                early = early[mask]
            x = obs[early]
            labels[early] = (labels[early] + apply(MIRROR_ACTION, teacher.act(apply(MIRROR_OBSERVATION, x))[0])) / 2
        data_obs, data_act = np.concatenate([data_obs, obs]), np.concatenate([data_act, labels])
        collected = time.perf_counter() - start
        actor.train()
        loss = fit(actor, data_obs, data_act, args.epochs, optimiser)
        actor.eval()
        print(f"round {round_} ({'teacher' if round_ == 0 else 'student'} rollout: {stats}) data {len(data_obs)} "
              f"mse {loss:.4f} collect {collected:.0f}s fit {time.perf_counter() - start - collected:.0f}s", flush=True)  # fmt: skip
        save_actor(model, args.out)
    env.close()


if __name__ == "__main__":
    main()
