"""mp4 videos of a recorded episode, of an edit and of a play, rendered off-screen (highway-env, MuJoCo via OSMesa/EGL).

Videos are made after the fact, from the store, in an env of their own opened with ``render_mode="rgb_array"``:
the episode is replayed from its seed and recorded actions (``sim.snapshots.replay``, which checks each
observation bit for bit against the recording), and an edit's branch is the engine's own ``branch`` with the
edit's ``edits`` (every member of a located set with its own value), filmed before each step. So rendering can
never change what the pipeline records, and a replay that rendering disturbed would fail loudly instead of
showing another episode. The mp4 is written by the ffmpeg binary that ships inside the ``imageio-ffmpeg`` wheel.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from xneuron_cli.envs import Env
from xneuron_cli.errors import XNeuronError
from xneuron_cli.policies import Policy
from xneuron_cli.sim.branching import Edit, branch
from xneuron_cli.sim.pair import open_from_store, open_pair
from xneuron_cli.sim.snapshots import replay
from xneuron_cli.store import Store
from xneuron_cli.store.records import ROLLOUT, EditResult, RolloutInfo

EDIT_COLOUR, OFF_COLOUR = (200, 30, 30), (60, 60, 60)


def caption(image: np.ndarray, lines: list[str], colour: tuple[int, int, int]) -> np.ndarray:
    """``image`` with ``lines`` written in a box at its top left (white text on ``colour``)."""
    pil = Image.fromarray(image)
    draw = ImageDraw.Draw(pil)
    size = max(12, min(20, image.shape[0] // 12))
    font = ImageFont.load_default(size=size)
    text = "\n".join(lines)
    box = draw.multiline_textbbox((6, 4), text, font=font, spacing=2)
    draw.rectangle((box[0] - 4, box[1] - 3, box[2] + 4, box[3] + 3), fill=colour)
    draw.multiline_text((6, 4), text, fill=(255, 255, 255), font=font, spacing=2)
    return np.asarray(pil)


def fps(env: Env) -> int:
    """Real time where the env's step allows it (10 where it does not say), within 5-30 frames per second."""
    return int(np.clip(round(env.real_time_fps() or 10.0), 5, 30))


def write_mp4(frames: list[np.ndarray], path: str | Path, rate: int) -> Path:
    """H.264 mp4 of ``frames`` (padded to even sizes, which yuv420p needs)."""
    import imageio.v2 as imageio

    path = Path(path)
    if not frames:
        raise XNeuronError("no frames to write: the episode has no steps")
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    pad = ((0, h % 2), (0, w % 2), (0, 0))
    try:
        with imageio.get_writer(path, fps=rate, codec="libx264", macro_block_size=2, quality=7) as writer:
            for f in frames:
                writer.append_data(np.pad(f, pad))
    except OSError as exc:
        raise XNeuronError(f"cannot write {path}: {exc}") from None
    return path


def rollout_frames(env: Env, seed: int, actions: np.ndarray, observations: np.ndarray, length: int) -> list[np.ndarray]:
    """Frames of a recorded episode replayed exactly: the start and after each of its ``length`` steps."""
    frames: list[np.ndarray] = []
    film = lambda t: frames.append(caption(env.frame(), [f"{env.name}  step {t}"], OFF_COLOUR))  # noqa: E731
    replay(env, seed, actions, observations, length, on_step=film)
    return frames


def rollout_video(store: Store, path: str | Path, episode: int = 0, policy: str | None = None) -> Path:
    """mp4 of recorded episode ``episode`` of the store's rollout."""
    rollout = store.group(ROLLOUT)
    env, _ = open_from_store(store, policy, render=True)
    try:
        frames = rollout_frames(
            env, int(rollout["episode_seeds"][episode]), rollout["actions"][episode], rollout["observations"][episode],
            int(rollout["length"][episode]),
        )  # fmt: skip
        return write_mp4(frames, path, fps(env))
    finally:
        env.close()


def _stack(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Two frames side by side, or one above the other for wide frames (a road strip), a white line between."""
    axis = 0 if a.shape[1] > a.shape[0] else 1
    line = np.full((4, a.shape[1], 3) if axis == 0 else (a.shape[0], 4, 3), 255, np.uint8)
    return np.concatenate([a, line, b], axis=axis)


def edit_frames(store: Store, step: str, env: Env, policy: Policy) -> tuple[list[np.ndarray], np.ndarray]:
    """Frames of the edit's first evaluation episode, unedited beside edited, and the edited attributes.

    The first ``before`` steps are the recording (shared); then the edited branch runs with the edit on for
    ``duration`` steps and off for ``after``, while the unedited side replays the recording. Returns the
    frames and the edited branch's attributes (duration + after, M), which equal the stored context.
    """
    rollout, result = store.group(ROLLOUT), EditResult.of(store.group(step))
    start, duration = result.start, result.duration
    before, after = result.context["before"], result.context["after"]
    s = _first_episode(rollout, start + duration)
    seed, actions, observations = int(rollout["episode_seeds"][s]), rollout["actions"][s], rollout["observations"][s]
    frames: list[np.ndarray] = []

    def shared(t: int) -> None:
        if t >= start - before and t < start:
            shot = caption(env.frame(), [f"step {t}", "edit off"], OFF_COLOUR)
            frames.append(_stack(shot, shot))

    snapshot = replay(env, seed, actions, observations, start, {start}, on_step=shared)[start]
    label = f"{result.target or 'manual'}: {result.label()}"
    edit = Edit.of_neurons(result.edits, RolloutInfo.of(rollout).layer_sizes, duration)
    edited, attrs = _branch_frames(env, policy, snapshot, edit, start, duration + after, label)
    unedited = _replay_frames(env, seed, snapshot, actions, observations, start, duration + after, int(rollout["length"][s]))
    for e, u in zip(edited, unedited):
        frames.append(_stack(u, e))
    return frames, attrs


def _first_episode(rollout, needed: int) -> int:
    """The first recorded episode long enough for the edit window: the edit's first evaluation episode."""
    lengths = rollout["length"][:]
    return int(np.flatnonzero(lengths >= needed)[0])


def _branch_frames(env: Env, policy: Policy, snapshot: tuple, edit: Edit, start: int, steps: int, label: str
                   ) -> tuple[list[np.ndarray], np.ndarray]:  # fmt: skip
    """The edited branch (the engine's own, filmed before each step; held once the env ended it): captioned frames
    and attributes."""
    frames: list[np.ndarray] = []

    def film(k: int) -> None:
        on = edit.on(k)
        lines = [f"step {start + k}  edited", f"EDIT ON  {label}" if on else "edit off"]
        frames.append(caption(env.frame(), lines, EDIT_COLOUR if on else OFF_COLOUR))

    attributes = branch(env, policy, snapshot, edit, steps, before_step=film).attributes
    for k in range(len(frames), steps):  # the env ended the branch: its last picture, held
        film(k)
    return frames, attributes


def _replay_frames(env: Env, seed: int, snapshot: tuple, actions: np.ndarray, observations: np.ndarray, start: int, steps: int,
                   length: int) -> list[np.ndarray]:  # fmt: skip
    """The unedited side: the recorded actions from ``start``, holding the last picture once the episode ended."""
    frames: list[np.ndarray] = []
    film = lambda t: frames.append(caption(env.frame(), [f"step {t}  unedited", "edit off"], OFF_COLOUR))  # noqa: E731
    replay(env, seed, actions, observations, min(start + steps - 1, length), start=(start, snapshot), on_step=film)
    while len(frames) < steps:
        film(start + len(frames))
    return frames


def edit_video(store: Store, step: str, path: str | Path, policy: str | None = None) -> Path:
    """mp4 of an edit (``edit/<name>``): the recording and the edited branch, the active edit captioned."""
    env, pol = open_from_store(store, policy, render=True)
    try:
        frames, _ = edit_frames(store, step, env, pol)
        return write_mp4(frames, path, fps(env))
    finally:
        env.close()


def play_video(record: dict, traces_path: str | Path, path: str | Path) -> Path:
    """A play replayed off-screen from its record and traces, the command on at each step captioned.

    Each replayed step's attributes must equal the traced ones bit for bit, so the video shows the play
    that was recorded, and rendering cannot have changed it.
    """
    arrays = np.load(traces_path)
    env, _ = open_pair(record["env"], {**record["env_kwargs"], "render_mode": "rgb_array"}, record["policy"])
    names, neurons = [str(n) for n in arrays["command_names"]], [str(n) for n in arrays["edit_neurons"]]
    frames = []
    try:
        for episode in record["episodes"]:
            env.reset(int(episode["seed"]))
            for row in np.flatnonzero(arrays["episode"] == episode["episode"]):
                command = int(arrays["command"][row])
                step = f"{env.name}  episode {episode['episode']}  step {int(arrays['step'][row])}"
                if command >= 0:
                    edits = ", ".join(f"{n} + {v:.3g}" for n, v in zip(neurons, arrays["edits"][row]) if v)
                    frames.append(caption(env.frame(), [step, f"COMMAND {names[command]}: {edits}"], EDIT_COLOUR))
                else:
                    frames.append(caption(env.frame(), [step, "no command"], OFF_COLOUR))
                env.step(arrays["actions"][row])
                if not np.array_equal(env.attributes(), arrays["attributes"][row]):
                    raise XNeuronError(f"replaying the play for its video diverged at row {row}; the env is not deterministic")
        return write_mp4(frames, path, fps(env))
    finally:
        env.close()
