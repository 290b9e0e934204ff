"""Train locomotion policies (SB3 PPO or SAC) on gymnasium MuJoCo envs: the library behind ``xneuron train``.

Why a module of its own: the bundled zoo (``ant-forward``, ``walker2d-forward``, ``halfcheetah-forward``) is
reproduced by ``make train-*``, and tests call :func:`train` directly on short runs.

- Deterministic given the seed: one env (DummyVecEnv), torch single-threaded, seeded SB3.
- Periodic evaluation with the deterministic action on fixed seeds (``EVAL_SEED0 + k``); the best policy by
  mean evaluation return is written to ``out`` (actor only, small) every time it improves.
- At the end the full model (critics, optimisers) and the replay buffer go to ``checkpoints``, so a longer
  run can continue from them (``--resume``).
- Evaluation goes through xneuron's own env adapter and policy loader, so the figures are those of the
  policy exactly as the pipeline runs it.
"""

from __future__ import annotations

import io
import json
import os
import signal
import threading
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from xneuron_cli.config import TrainConfig, default
from xneuron_cli.errors import XNeuronError, setting

ALGOS = ("ppo", "sac")
EVAL_SEED0 = 1000
EPISODE_STEPS = 1000
#: Keys of an SB3 policy state dict the deterministic actor never reads: dropped from the bundled zips.
CRITIC_PREFIXES = ("critic.", "critic_target.", "value_net.", "mlp_extractor.value_net.", "log_std")

#: Called with the number of environment steps just done.
StepCallback = Callable[[int], None]
#: Called with one evaluation's figures (``steps``, ``mean_return``, ``std_return``, ``best``...).
EvalCallback = Callable[[dict], None]


def env_id(spec: str) -> str:
    """``gym:Ant-v5`` or ``Ant-v5`` -> ``Ant-v5``."""
    return spec.removeprefix("gym:")


def check_inputs(env: str, algo: str, steps: int, env_kwargs: dict[str, Any]) -> None:
    """Refuse bad input before any work, with one-line messages: unknown env/algo, steps <= 0, no Box action."""
    import gymnasium as gym

    if algo not in ALGOS:
        raise XNeuronError(f"unknown {setting('algo', repr(algo))}; use one of {', '.join(ALGOS)}")
    if steps <= 0:
        raise XNeuronError(f"{setting('steps')} must be > 0 (got {steps})")
    from xneuron_cli.envs import make_gym

    probe = make_gym(env_id(env), env_kwargs)
    space = probe.action_space
    probe.close()
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise XNeuronError(f"{env_id(env)} has a {type(space).__name__} action space; xneuron train needs a continuous Box")


def env_mirror(env: str, env_kwargs: dict[str, Any]) -> tuple[Any, Any]:
    """The env's (observation mirror, action mirror), refused in one line where it declares none."""
    from xneuron_cli.envs import make_gym

    probe = make_gym(env_id(env), env_kwargs)
    mirrors = getattr(probe.unwrapped, "observation_mirror", None), getattr(probe.unwrapped, "action_mirror", None)
    probe.close()
    if None in mirrors:
        raise XNeuronError(f"{env_id(env)} declares no mirror symmetry (observation_mirror, action_mirror); drop {setting('mirror')}")
    return mirrors


def build_model(algo: str, env: str, env_kwargs: dict[str, Any], seed: int, steps: int, mirror: bool = False,
                mirror_buffer: bool = False, width: int = 256) -> Any:  # fmt: skip
    """SB3 model with 2x256 tanh hidden layers (the actor xneuron hooks); standard MuJoCo hyperparameters.

    ``width``: the actor's hidden width (a wide policy for screening, issue 31); the critics stay 2x256, since only
    the actor's neurons are read and the critics' cost is paid every gradient step.

    ``mirror`` (SAC only): a mirror-equivariant actor and a replay buffer of each transition and its mirror
    (``xneuron_cli.training.mirror``), for an env that declares its mirror symmetry. ``mirror_buffer``: a plain actor
    trained on that buffer (symmetry by training, Yu, Turk and Liu 2018: nothing ties its neurons)."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    if (mirror or mirror_buffer) and algo != "sac":
        raise XNeuronError(f"{setting('mirror' if mirror else 'mirror_buffer')} needs {setting('algo', 'sac')}")
    torch.set_num_threads(1)
    venv = DummyVecEnv([lambda: Monitor(gym.make(env_id(env), **env_kwargs))])
    if algo == "sac":
        kwargs: dict[str, Any] = {"net_arch": _net_arch(width), "activation_fn": torch.nn.Tanh}
        policy, extra, buffer = "MlpPolicy", {}, min(1_000_000, steps)  # sized to the run: a short run's checkpoint stays small
        if mirror or mirror_buffer:
            from xneuron_cli.training.mirror import MirrorReplayBuffer, MirrorSACPolicy

            observation_mirror, action_mirror = env_mirror(env, env_kwargs)
            buffer = min(2_000_000, 2 * steps)  # two transitions a step
            if mirror:
                policy = MirrorSACPolicy
                kwargs.update(observation_mirror=observation_mirror, action_mirror=action_mirror)
            extra = {"replay_buffer_class": MirrorReplayBuffer,
                     "replay_buffer_kwargs": {"observation_mirror": observation_mirror, "action_mirror": action_mirror}}  # fmt: skip
        return SAC(policy, venv, buffer_size=buffer, learning_starts=min(10_000, max(100, steps // 10)), policy_kwargs=kwargs,
                   seed=seed, device="cpu", verbose=0, **extra)  # fmt: skip
    kwargs = {"net_arch": {"pi": [width, width], "vf": [256, 256]}, "activation_fn": torch.nn.Tanh, "log_std_init": -1.0}
    return PPO("MlpPolicy", venv, n_steps=min(2048, max(64, steps)), batch_size=64, n_epochs=10, learning_rate=3e-4,
               gae_lambda=0.95, gamma=0.99, policy_kwargs=kwargs, seed=seed, device="cpu", verbose=0)  # fmt: skip


def _net_arch(width: int) -> list[int] | dict[str, list[int]]:
    """SB3's ``net_arch``: the plain list at the default width, so earlier runs' settings and weights stay the same."""
    return [256, 256] if width == 256 else {"pi": [width, width], "qf": [256, 256]}


def save_actor(model: Any, path: Path) -> None:
    """An SB3 zip with only what the deterministic actor needs (no critics, optimisers or log-std).

    ``load_policy`` loads it (it rebuilds the policy class and loads the actor weights); SB3's own
    ``SAC.load`` needs the full checkpoint instead, which :func:`train` keeps under its checkpoints dir.
    """
    import torch
    from stable_baselines3.common.save_util import data_to_json

    from xneuron_cli.training.mirror import MirrorSACPolicy, plain_actor_state

    data = {k: getattr(model, k) for k in ("policy_class", "policy_kwargs", "observation_space", "action_space")}
    state, note = model.policy.state_dict(), {"actor_only": True}
    if isinstance(model.policy, MirrorSACPolicy):  # saved as the plain MLP its constrained weights compute
        from stable_baselines3.sac.policies import SACPolicy

        data["policy_class"] = SACPolicy
        data["policy_kwargs"] = {k: v for k, v in model.policy_kwargs.items() if k not in ("observation_mirror", "action_mirror")}
        state = plain_actor_state(model.policy)
        note["mirror"] = {"observation": model.policy.observation_mirror, "action": model.policy.action_mirror,
                          "hidden": "units i and i + width/2 of each layer are mirror twins"}  # fmt: skip
    state = {k: v for k, v in state.items() if not k.startswith(CRITIC_PREFIXES)}
    buffer = io.BytesIO()
    torch.save(state, buffer)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")  # written whole, then renamed: a kill never leaves half a zip
    with zipfile.ZipFile(partial, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("data", data_to_json(data))
        archive.writestr("policy.pth", buffer.getvalue())
        archive.writestr("_xneuron", json.dumps(note))
    os.replace(partial, path)


def episode(act: Callable[[np.ndarray], np.ndarray], env: Any, seed: int, max_steps: int = EPISODE_STEPS) -> dict:
    """One deterministic episode on an xneuron Env: return, distance along x, mean speed along the root body's
    own heading (what a body-frame walker is rewarded for), steps, fall (termination)."""
    obs = env.reset(seed)
    data, root = env.env.data, env.root
    x0 = float(data.qpos[0])
    total, steps, done, forward = 0.0, 0, False, 0.0
    while steps < max_steps and not done:
        before, facing = data.xpos[root, :2].copy(), data.xmat[root].reshape(3, 3)[:2, 0].copy()
        obs, reward, done, _ = env.step(act(obs))
        forward += float((data.xpos[root, :2] - before) @ (facing / max(float(np.linalg.norm(facing)), 1e-9)))
        total += reward
        steps += 1
    return {"return": total, "distance_x": float(data.qpos[0]) - x0, "forward_speed": forward / (steps * env.env.dt),
            "steps": steps, "fell": bool(done)}  # fmt: skip


def summarise(episodes: list[dict], seeds: list[int]) -> dict:
    returns = np.array([e["return"] for e in episodes])
    distances = np.array([e["distance_x"] for e in episodes])
    return {
        "seeds": seeds,
        "episode_steps": EPISODE_STEPS,
        "mean_return": round(float(returns.mean()), 1),
        "std_return": round(float(returns.std()), 1),
        "mean_distance_x": round(float(distances.mean()), 2),
        "std_distance_x": round(float(distances.std()), 2),
        "mean_forward_speed": round(float(np.mean([e["forward_speed"] for e in episodes])), 3),
        "falls": int(sum(e["fell"] for e in episodes)),
        "returns": [round(float(r), 1) for r in returns],
    }


def evaluate(policy: str, env: str, env_kwargs: dict[str, Any] | None = None, episodes: int = 10) -> dict:
    """Evaluate a policy file (or bundled name) exactly as the pipeline loads it, over seeds 1000..1000+E-1."""
    from xneuron_cli.sim.pair import open_pair

    xenv, pol = open_pair("gym:" + env_id(env), env_kwargs or {}, policy)
    seeds = list(range(EVAL_SEED0, EVAL_SEED0 + episodes))
    try:
        return summarise([episode(lambda o: pol.act(o)[0], xenv, s) for s in seeds], seeds)
    finally:
        xenv.close()


def _evaluate_model(model: Any, xenv: Any, episodes: int) -> dict:
    seeds = list(range(EVAL_SEED0, EVAL_SEED0 + episodes))
    return summarise([episode(lambda o: model.predict(o, deterministic=True)[0], xenv, s) for s in seeds], seeds)


def _callback(model_out: Path, xenv: Any, eval_every: int, eval_episodes: int, on_step: StepCallback | None,
              on_eval: EvalCallback | None, history: list[dict], start: float, checkpoints: Path | None = None,
              checkpoint_every: int = 0) -> Any:  # fmt: skip
    from stable_baselines3.common.callbacks import BaseCallback

    class Periodic(BaseCallback):
        """Advances the bar; every ``eval_every`` steps evaluates and keeps the best actor in ``model_out``;
        every ``checkpoint_every`` steps (0: never) saves the full model and buffer, so a killed run loses little."""

        def _on_step(self) -> bool:
            if on_step:
                on_step(1)
            if self.num_timesteps % eval_every == 0:
                self.evaluate_now()
            if checkpoints is not None and checkpoint_every and self.num_timesteps % checkpoint_every == 0:
                _save_checkpoint(self.model, checkpoints)
            return True

        def evaluate_now(self) -> None:
            result = _evaluate_model(self.model, xenv, eval_episodes)
            best = not history or result["mean_return"] > max(h["mean_return"] for h in history)
            row = {"steps": int(self.num_timesteps), "wall_seconds": round(time.perf_counter() - start, 1), **result, "best": best}
            history.append(row)
            if best:
                save_actor(self.model, model_out)
            if on_eval:
                on_eval(row)

    return Periodic()


def train(
    env: str,
    algo: str,
    steps: int,
    out: Path,
    seed: int = default(TrainConfig, "seed"),
    env_kwargs: dict[str, Any] | None = None,
    eval_every: int = default(TrainConfig, "eval_every"),
    eval_episodes: int = default(TrainConfig, "eval_episodes"),
    checkpoints: Path | None = None,
    resume: Path | None = None,
    on_step: StepCallback | None = None,
    on_eval: EvalCallback | None = None,
    command: str = "",
    final_episodes: int = 10,
    checkpoint_every: int = default(TrainConfig, "checkpoint_every"),
    mirror: bool = default(TrainConfig, "mirror"),
    mirror_buffer: bool = default(TrainConfig, "mirror_buffer"),
    width: int = default(TrainConfig, "width"),
) -> dict:
    """Train, evaluate every ``eval_every`` steps (and at the end), keep the best actor in ``out``; return the report.

    ``out`` gets the best actor by mean evaluation return; ``out``'s ``.json`` the report; ``checkpoints``
    (default ``<out>.checkpoints/``) the full last model and replay buffer for ``resume``, written every
    ``checkpoint_every`` steps and at the end. The report's
    ``evaluation`` measures the saved best actor, loaded as the pipeline loads it, over ``final_episodes`` seeds.
    ``mirror``: a mirror-equivariant actor trained on mirrored transitions too; ``mirror_buffer``: a plain actor trained
    on them; ``width``: the actor's hidden width (:func:`build_model`).
    """
    env_kwargs = dict(env_kwargs or {})
    check_inputs(env, algo, steps, env_kwargs)
    if eval_every <= 0 or eval_episodes <= 0:
        raise XNeuronError(f"{setting('eval_every')} and {setting('eval_episodes')} must be > 0")
    out = Path(out).with_suffix(".zip")
    checkpoints = Path(checkpoints) if checkpoints else out.with_suffix(".checkpoints")
    model = _load_or_build(algo, env, env_kwargs, seed, steps, resume, mirror, mirror_buffer, width)
    from xneuron_cli.envs import make_env

    xenv = make_env("gym:" + env_id(env), env_kwargs)
    history = _previous_evaluations(out) if resume is not None else []
    first_step, start = int(model.num_timesteps), time.perf_counter()
    callback = _callback(out, xenv, eval_every, eval_episodes, on_step, on_eval, history, start, checkpoints, checkpoint_every)
    interrupted = _learn(model, steps, callback, resume is not None)
    if not history or history[-1]["steps"] != model.num_timesteps:
        callback.evaluate_now()
    seconds = time.perf_counter() - start
    xenv.close()
    _save_checkpoint(model, checkpoints)
    report = {
        "command": command,
        "env": "gym:" + env_id(env),
        "env_kwargs": env_kwargs,
        "algo": algo,
        "steps": int(model.num_timesteps),
        "seed": seed,
        "hidden": f"2x{width} tanh" + (f", mirror-equivariant (units i and i+{width // 2} of a layer are twins)" if mirror else ""),
        **({"trained_on": "each transition and its mirror (symmetry by training)"} if mirror_buffer else {}),
        "train_wall_seconds": round(seconds, 1),
        "interrupted": interrupted,
        "steps_per_second": round((model.num_timesteps - first_step) / seconds, 1),
        "best": max(history, key=lambda h: h["mean_return"]),
        "evaluation": evaluate(str(out), env, env_kwargs, episodes=final_episodes),
        "evaluations": history,
        "zip_bytes": out.stat().st_size,
        "checkpoints": str(checkpoints),
    }
    out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def _learn(model: Any, steps: int, callback: Any, resumed: bool) -> bool:
    """``model.learn``; Ctrl-C or SIGTERM end it early (returns True) so the run still checkpoints and reports."""
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _interrupt) if main else None
    try:
        model.learn(total_timesteps=steps, callback=callback, progress_bar=False, reset_num_timesteps=not resumed)
    except KeyboardInterrupt:
        return True
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return False


def _previous_evaluations(out: Path) -> list[dict]:
    """The evaluations an earlier run recorded beside ``out``, so a resumed run only replaces a better actor."""
    report = out.with_suffix(".json")
    return json.loads(report.read_text()).get("evaluations", []) if report.exists() else []


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _load_or_build(algo: str, env: str, env_kwargs: dict[str, Any], seed: int, steps: int, resume: Path | None,
                   mirror: bool = False, mirror_buffer: bool = False, width: int = 256) -> Any:  # fmt: skip
    """A fresh model, or the full checkpoint (and replay buffer) a previous run left in ``resume``, its random
    generators and env reseeded with ``seed`` where that is not the checkpoint's own."""
    if resume is None:
        return build_model(algo, env, env_kwargs, seed, steps, mirror, mirror_buffer, width)
    from stable_baselines3 import PPO, SAC

    model_file = Path(resume) / "last.zip"
    if not model_file.exists():
        raise XNeuronError(f"{setting('resume', resume)}: no last.zip there; pass the checkpoints dir a previous train wrote")
    fresh = build_model(algo, env, env_kwargs, seed, steps, mirror, mirror_buffer, width)
    model = (SAC if algo == "sac" else PPO).load(str(model_file), env=fresh.get_env(), device="cpu")
    if seed != model.seed:  # loading reseeds with the checkpoint's seed: another seed makes a second, diverging continuation
        model.seed = seed
        model.set_random_seed(seed)
    buffer = Path(resume) / "replay_buffer.pkl"
    if algo == "sac" and buffer.exists():
        model.load_replay_buffer(str(buffer))
    return model


def _save_checkpoint(model: Any, checkpoints: Path) -> None:
    """The full model and replay buffer, each written to a temporary name and renamed over the last one, so a
    kill while saving leaves the previous checkpoint whole."""
    checkpoints.mkdir(parents=True, exist_ok=True)
    model.save(str(checkpoints / "last.partial.zip"))
    if hasattr(model, "replay_buffer"):
        model.save_replay_buffer(str(checkpoints / "replay_buffer.partial.pkl"))
        os.replace(checkpoints / "replay_buffer.partial.pkl", checkpoints / "replay_buffer.pkl")
    os.replace(checkpoints / "last.partial.zip", checkpoints / "last.zip")


def measure(policy: Path, env: str, env_kwargs: dict[str, Any] | None = None, note: str = "") -> dict:
    """Measure a policy file over 10 seeds and record it in the ``.json`` beside it (keeping what a run wrote there).

    For a checkpoint taken while its training still runs: the training writes the report only when it ends.
    """
    report_path = Path(policy).with_suffix(".json")
    report = json.loads(report_path.read_text()) if report_path.exists() else {"env": "gym:" + env_id(env)}
    report["evaluation"] = evaluate(str(policy), env, env_kwargs)
    report["zip_bytes"] = Path(policy).stat().st_size
    if note:
        report["note"] = note
    report_path.write_text(json.dumps(report, indent=2) + "\n")
    return report
