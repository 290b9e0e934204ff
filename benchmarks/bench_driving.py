"""How fast the ``metadrive-like`` env steps and branches, per traffic density (the figures of docs/driving-env.md).

    SDL_VIDEODRIVER=dummy python benchmarks/bench_driving.py

Steps/s of a lane-keeping controller that follows the leader in its lane (episode resets included), the
vehicles simulated, and ``get_state``/``set_state`` timed after 100 steps (mean of 50 calls).
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from xneuron_cli.envs.driving import FOLLOW_GAP, FOLLOW_TIME, SENSOR_RANGE, SPEED_SCALE, MetaDriveLikeEnv, make_env


def _lane_keeper(env: MetaDriveLikeEnv, obs: np.ndarray, speed: float = 22.0) -> np.ndarray:
    """A proportional lane-keeping controller that follows the current-lane leader (for the benchmark)."""
    v, _, _, heading, _, offset = env.attributes()
    gap, rel = obs[14] * SENSOR_RANGE, obs[15] * SPEED_SCALE
    if gap < SENSOR_RANGE:
        speed = min(speed, max(v + rel + (gap - FOLLOW_GAP) / FOLLOW_TIME, 0.0))
    steer = -(0.5 * offset + 1.5 * heading) / env.config["steering_range"][1]
    throttle = (speed - v) / 2.5 / env.config["acceleration_range"][1]
    return np.clip(np.array([throttle, steer], dtype=np.float32), -1.0, 1.0)


def benchmark(densities: tuple[int, ...] = (0, 1, 6), steps: int = 3000) -> dict[str, dict[str, float]]:
    """Steps/s (lane keeper, resets included) and get_state/set_state times (after 100 steps) per density."""
    out = {}
    for density in densities:
        env = make_env(density=density)
        obs, _ = env.reset(seed=0)
        episodes, start = 1, time.perf_counter()
        for _ in range(steps):
            obs, _, terminated, truncated, _ = env.step(_lane_keeper(env, obs))
            if terminated or truncated:
                obs, _ = env.reset(seed=episodes)
                episodes += 1
        rate = steps / (time.perf_counter() - start)
        obs, _ = env.reset(seed=0)
        for _ in range(100):
            obs, *_ = env.step(_lane_keeper(env, obs))
        t0 = time.perf_counter()
        for _ in range(50):
            state = env.get_state()
        t1 = time.perf_counter()
        for _ in range(50):
            env.set_state(state)
        t2 = time.perf_counter()
        out[f"density_{density}"] = {
            "steps_per_s": round(rate, 1),
            "vehicles_simulated": len(env.road.vehicles),
            "get_state_ms": round((t1 - t0) / 50 * 1e3, 3),
            "set_state_ms": round((t2 - t1) / 50 * 1e3, 3),
        }
    return out


if __name__ == "__main__":
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    print(json.dumps(benchmark(), indent=2))
