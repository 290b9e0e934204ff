"""How often body-frame Ant actors reach the first checkpoint alone, on many fresh episodes (docs/distill-notes.md).

Run as PYTHONPATH=. .venv/bin/python scripts/es_screen.py ACTOR [ACTOR ...] [--episodes N] [--base B]

ACTOR is an SB3 zip or an ES state (``runs/checkpoints/*.npz`` from scripts/es_straight.py, its centre). Why: the
ES runs' own validation (40 seeds) cannot tell a 0.6 walker from a 0.65 one, and the course's scorer
(scripts/course_first_checkpoint.py) runs one episode at a time. This runs N episodes of 200 steps in lockstep
with es_straight's scorer (float64 numpy; on the course's 200 seed-100 episodes it gives generation 80's 0.675
where the course gives 0.68) and prints the share that came within 1.5 m of (8, 0), the course's first
checkpoint, with a 95% bootstrap interval; the share that came within 1.5 m of the point 8 m along the episode's
own initial heading (the reset's yaw, which a body-frame policy cannot see, taken out); and the falls. Episode
seeds are ``episode_seed(B, e)``: the default B = 6666 is none of the course's, the ES runs' or their validation's.
``--spread`` also prints where the bearing error comes from: the reset's yaw, the bearing of the torso's
displacement at step 70 with and without it, and the torso's own turn by step 30 (the fork).
"""

import argparse

import numpy as np
from es_straight import ENV, act, load, resets, score, yaw

from xneuron_cli.envs import make_env
from xneuron_cli.experiments.stats import bootstrap_mean
from xneuron_cli.method.rollout import episode_seed


def actor(path: str) -> list[np.ndarray]:
    """The actor's six arrays from an SB3 zip or an ES state's centre."""
    if path.endswith(".npz"):
        state = np.load(path)
        return [state[f"t{i}"] for i in range(6)]
    return load(path)


def shares(path: str, seeds: list[int], env) -> dict:
    """Per-episode reach of the world's (8, 0) and of 8 m along the initial heading, within 200 steps; falls."""
    params = actor(path)
    _, world, fell = score(env, [params], seeds, 200)
    _, ahead, _ = score(env, [params], seeds, 200, ahead=True)
    return {"world": world[0], "ahead": ahead[0], "falls": int(fell[0].sum())}


def spread(path: str, seeds: list[int], env, steps: int = 70) -> None:
    """Print the reset yaw's spread, the bearing at ``steps`` with and without it, and the turn by step 30 (over
    the episodes that did not fall by ``steps``)."""
    params = [t[None] for t in actor(path)]
    first, starts = resets(env, seeds)
    env.restore_many(starts)
    n, obs = len(seeds), np.stack(first)[None].astype(np.float64)
    start, yaws, alive = env._states[:n, 1:3].copy(), [yaw(env._states[:n])], np.ones(n, bool)
    rows = np.arange(n)
    for _ in range(steps):
        o, done, _, _ = env.step_many(rows, act(params, obs).reshape(n, -1))
        obs[0], alive = o, alive & ~done
        yaws.append(yaw(env._states[:n]))
    d = (env._states[:n, 1:3] - start)[alive]
    reset = np.degrees(yaws[0])[alive]
    bearing = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
    turned = np.degrees(np.unwrap(np.stack(yaws), axis=0)[30] - yaws[0])[alive]
    print(f"  {alive.sum()} that did not fall by step {steps}: reset yaw sd {reset.std():.1f} deg (max |.| "
          f"{abs(reset).max():.1f}; within 10.8 deg, where walking "
          f"straight along it passes (8, 0): {np.mean(abs(reset) < 10.8):.2f}); bearing at step {steps} sd "
          f"{bearing.std():.1f}, correlation with the reset yaw {np.corrcoef(bearing, reset)[0, 1]:.2f}, bearing minus "
          f"reset yaw sd {(bearing - reset).std():.1f}; the torso's turn by step 30 in 10-deg bins from -40 to 40: "
          f"{np.histogram(turned, bins=np.arange(-40, 41, 10))[0].tolist()} (|.| >= 10: {np.sum(abs(turned) >= 10)})",
          flush=True)  # fmt: skip
    rng = np.random.default_rng(0)
    for sd in (4.0, 6.0, float((bearing - reset).std())):  # what a smaller start-up error would give
        miss = reset + rng.normal(0.0, sd, (1000, len(reset)))
        print(f"  a normal bearing error of sd {sd:.1f} deg on these reset yaws: within 10.8 deg in "
              f"{np.mean(abs(miss) < 10.8):.2f}", flush=True)  # fmt: skip


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("actors", nargs="+")
    p.add_argument("--episodes", type=int, default=500)
    p.add_argument("--base", type=int, default=6666, help="episode seeds episode_seed(base, e)")
    p.add_argument("--spread", action="store_true", help="also where the bearing error comes from")
    a = p.parse_args()
    env = make_env(ENV, {})
    seeds = [episode_seed(a.base, e) for e in range(a.episodes)]
    for path in a.actors:
        s = shares(path, seeds, env)
        world = bootstrap_mean([s["world"].astype(float)])
        print(f"{path}: {a.episodes} episodes (base {a.base}), first checkpoint on the way out {s['world'].sum()} = "
              f"{world['mean']:.3f} [{world['low']:.3f}, {world['high']:.3f}]; 8 m along its initial heading "
              f"{s['ahead'].mean():.3f}; falls in 200 steps {s['falls']}", flush=True)  # fmt: skip
        if a.spread:
            spread(path, seeds, env)
