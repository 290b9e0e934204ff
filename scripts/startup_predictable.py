"""Can a memoryless policy know the planner's correction? Held-out R^2 of the planned twin offset from the observation.

Run as PYTHONPATH=. .venv/bin/python scripts/startup_predictable.py [--episodes E] (docs/distill-notes.md).

``scripts/straight_startup.py`` steers the mirror student straight with a planner that sees where the torso is
against its start's line. ``scripts/distill_straight.py`` fits the student to that steered teacher and does not
get straighter. This asks why: over ``--episodes`` teacher start-ups (the planner steering, as in the distillation's
round 0), record each observation of the first ``--startup`` steps with the offset planned at it (every ``--hold``
steps), then fit an MLP from the observation to the offset on the first 2/3 of the episodes (each also mirrored,
with the offset's sign flipped: the planner is mirror-symmetric) and measure R^2 on the rest. Near 1: the
observation says which way and how much to correct, and the failure is the distillation's; near 0: the planner's
labels cannot be learned as they are. ``--reckon`` adds what memory of the observations could give (:func:`reckon`),
to tell an observation that lacks the start's frame from labels that are no smooth function of the state.
"""

import argparse

import numpy as np
import torch

from scripts.straight_startup import offset, plan
from xneuron_cli.envs import make_env
from xneuron_cli.envs.mujoco.ant_bodyframe import MIRROR_OBSERVATION
from xneuron_cli.sim.pair import fit_policy
from xneuron_cli.training.mirror import apply

ENV, STUDENT = "gym:xneuron/AntBodyFrame-v0", "checkpoints/ant-mirror-distilled.zip"
DT, YAW_RATE = 0.05, 9  # the env's step (s) and the yaw rate's place in the observation (rad/s, torso frame)
#: The two dead-reckoned floats flip under the mirror, as the yaw rate and lateral velocity do.
RECKON_MIRROR = (tuple(MIRROR_OBSERVATION[0]) + (26, 27), tuple(MIRROR_OBSERVATION[1]) + (-1.0, -1.0))


def reckon(turn: float, xy: np.ndarray, obs: np.ndarray) -> tuple[float, np.ndarray]:
    """One step of dead reckoning from the observation alone: the turn since reset (the yaw rate summed) and the
    position in the start's frame (the body-frame velocity turned by that turn, summed)."""
    turn += DT * float(obs[YAW_RATE])
    c, s = np.cos(turn), np.sin(turn)
    return turn, xy + DT * np.array([c * obs[4] - s * obs[5], s * obs[4] + c * obs[5]])


def startup(env, teacher, seed: int, steps: int, hold: int, horizon: int, reckon: bool) -> tuple[np.ndarray, np.ndarray]:
    """One planner-steered start-up: the observation at each plan (with ``reckon``, and what a policy with memory of
    its observations could integrate since the reset: its turn, from the yaw rate, and its lateral offset, from the
    body-frame velocity turned by that), and the offset planned there."""
    obs = env.reset(seed)
    start, yaw0 = env.root_position(), env.root_yaw()
    observations, values, turn, xy = [], [], 0.0, np.zeros(2)
    for t in range(steps):
        if t % hold == 0:
            value = plan(env, teacher, obs, hold, horizon, start, yaw0)
            observations.append(np.concatenate([obs, [turn, xy[1]]]) if reckon else obs)
            values.append(value)
        obs, _, done, _ = env.step(teacher.act(obs, offset(len(teacher.neuron_names), value))[0])
        turn, xy = reckon(turn, xy, obs)
        if done:
            break
    return np.asarray(observations, np.float32), np.asarray(values, np.float32)


def check_reckoning(env, policy, seeds=(2_000_000, 2_000_001), marks=(10, 30, 60, 100)) -> None:
    """Print the dead-reckoned turn and lateral offset against the simulator's, on the student's own start-ups."""
    for seed in seeds:
        obs = env.reset(seed)
        start, yaw0, turn, xy = env.root_position(), env.root_yaw(), 0.0, np.zeros(2)
        for t in range(1, max(marks) + 1):
            obs, _, _, _ = env.step(policy.act(obs)[0])
            turn, xy = reckon(turn, xy, obs)
            if t in marks:
                d, cy, sy = env.root_position() - start, np.cos(yaw0), np.sin(yaw0)
                true_turn = float(np.angle(np.exp(1j * (env.root_yaw() - yaw0))))
                print(f"seed {seed} step {t}: turn {turn:.3f} (simulator {true_turn:.3f}) rad, lateral {xy[1]:.2f} "
                      f"(simulator {-sy * d[0] + cy * d[1]:.2f}) m")  # fmt: skip


def r2(model, x: np.ndarray, y: np.ndarray) -> float:
    with torch.no_grad():
        pred = model(torch.as_tensor(x))[:, 0].numpy()
    return float(1 - ((pred - y) ** 2).sum() / ((y - y.mean()) ** 2).sum())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=60)
    parser.add_argument("--startup", type=int, default=100)
    parser.add_argument("--hold", type=int, default=5)
    parser.add_argument("--horizon", type=int, default=40)
    parser.add_argument("--reckon", action="store_true",
                        help="also give the MLP the turn and lateral offset integrated from the observations since reset")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    env = make_env(ENV, {})
    teacher = fit_policy(env, STUDENT)
    if args.reckon:
        check_reckoning(env, teacher)
    runs = [startup(env, teacher, 2_000_000 + e, args.startup, args.hold, args.horizon, args.reckon) for e in range(args.episodes)]
    split = 2 * args.episodes // 3
    x_fit = np.concatenate([r[0] for r in runs[:split]])
    y_fit = np.concatenate([r[1] for r in runs[:split]])
    mirror = RECKON_MIRROR if args.reckon else MIRROR_OBSERVATION
    x_fit, y_fit = np.concatenate([x_fit, apply(mirror, x_fit)]), np.concatenate([y_fit, -y_fit])
    x_test, y_test = np.concatenate([r[0] for r in runs[split:]]), np.concatenate([r[1] for r in runs[split:]])
    mean, std = x_fit.mean(0), x_fit.std(0) + 1e-6
    model = torch.nn.Sequential(torch.nn.Linear(x_fit.shape[1], 128), torch.nn.Tanh(), torch.nn.Linear(128, 128),
                                torch.nn.Tanh(), torch.nn.Linear(128, 1))  # fmt: skip
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3, weight_decay=1e-4)
    xf, yf = torch.as_tensor((x_fit - mean) / std), torch.as_tensor(y_fit)
    xt = ((x_test - mean) / std).astype(np.float32)
    best = -np.inf
    for epoch in range(300):
        order = torch.randperm(len(xf))
        for i in range(0, len(xf), 128):
            idx = order[i:i + 128]
            loss = torch.mean((model(xf[idx])[:, 0] - yf[idx]) ** 2)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        if epoch % 50 == 49:
            fit_r2, test_r2 = r2(model, xf.numpy(), y_fit), r2(model, xt, y_test)
            best = max(best, test_r2)
            print(f"epoch {epoch + 1}: R^2 fit {fit_r2:.3f}, held-out {test_r2:.3f}", flush=True)
    sign = float(np.mean(np.sign(model(torch.as_tensor(xt))[:, 0].detach().numpy()) == np.sign(y_test)))
    print(f"{'reckoned: ' if args.reckon else ''}{args.episodes} start-ups ({len(x_test)} held-out plans): offsets mean |v| {np.abs(y_test).mean():.2f}, "
          f"share zero {np.mean(y_test == 0):.2f}; best held-out R^2 {best:.3f}; sign agreement {sign:.2f}", flush=True)


if __name__ == "__main__":
    main()
