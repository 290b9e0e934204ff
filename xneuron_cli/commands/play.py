"""``xneuron play``: human-AI shared control, live in a pygame window or from a timed script.

Both paths run one :class:`Game`: the policy drives, a :class:`~xneuron_cli.commands.agent.CommandedAgent` adds the
active command's neuron edits, and every step's attributes, action, command and edits go into the traces.
Every command given is logged with its step and wall time in a run record; their count is the paper's
"human involvement". Formats: docs/play.md.
"""

from __future__ import annotations

import io
import itertools
import json
import time
import zipfile
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from xneuron_cli.commands.agent import SUSTAINED, CommandedAgent
from xneuron_cli.commands.files import CommandsFile, check_fits, load_commands, message
from xneuron_cli.config import read_yaml
from xneuron_cli.envs import Env
from xneuron_cli.errors import XNeuronError, setting
from xneuron_cli.method.rollout import episode_seed
from xneuron_cli.policies import Policy
from xneuron_cli.policies.base import file_fingerprint
from xneuron_cli.sim.pair import open_pair

RECORD_FORMAT = 1


# ----------------------------------------------------------------------------------------------- scripts
class ScriptEntry(BaseModel):
    """One timed command: on at steps ``start`` .. ``end - 1`` (``end`` defaults to start + its hold)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    command: str
    start: int = Field(ge=0)
    end: int | None = None

    @model_validator(mode="after")
    def _ordered(self) -> ScriptEntry:
        if self.end is not None and self.end <= self.start:
            raise ValueError(f"end {self.end} is not after start {self.start}")
        return self


def load_script(path: str | Path, commands: CommandsFile, steps: int) -> list[tuple[str, int, int]]:
    """A script as sorted ``(command, start, end)``: known commands only, inside the play, not overlapping."""
    path = Path(path)
    raw = read_yaml(path, "script", "see docs/play.md, e.g. `- {command: turn_left, start: 50, end: 60}`")
    if not isinstance(raw, list):
        raise XNeuronError(f"{path} must be a YAML list of {{command, start, end}}; see docs/play.md")
    entries = []
    for k, item in enumerate(raw):
        try:
            entry = ScriptEntry(**item) if isinstance(item, dict) else ScriptEntry.model_validate(item)
        except ValidationError as exc:
            raise XNeuronError(f"{path}: entry {k + 1}: {message(exc)}") from None
        if entry.command not in commands.commands:
            raise XNeuronError(
                f"{path}: entry {k + 1}: unknown command {entry.command!r}; the commands file has {', '.join(commands.commands)}"
            )
        command = commands.commands[entry.command]
        end = entry.end if entry.end is not None else steps if command.sustained else entry.start + command.hold
        if entry.start >= steps:
            raise XNeuronError(f"{path}: entry {k + 1} starts at step {entry.start} but the play has {steps} steps; raise {setting('steps')}")
        entries.append((entry.command, entry.start, end))
    entries.sort(key=lambda e: e[1])
    for (a, a0, a1), (b, b0, _) in itertools.pairwise(entries):
        if b0 < a1:
            raise XNeuronError(f"{path}: {b} at step {b0} starts before {a} (steps {a0}-{a1 - 1}) ends; one command is on at a time")
    return entries


# ------------------------------------------------------------------------------------------------ game
@dataclass
class Episode:
    episode: int
    seed: int
    steps: int = 0
    ended: str | None = None  # "done" (the env ended it), "steps" (--steps reached), "reset", "quit"
    reward: float = 0.0
    commands: int = 0


@dataclass
class Game:
    """One play: episodes of at most ``steps`` steps, the commands given, and per-step traces."""

    env: Env
    agent: CommandedAgent
    seed: int
    steps: int
    episodes: list[Episode] = field(default_factory=list)
    log: list[dict] = field(default_factory=list)
    rows: dict[str, list] = field(default_factory=lambda: {k: [] for k in TRACE_KEYS})

    def __post_init__(self) -> None:
        self.started = time.time()
        self.obs = self._new_episode()

    def _new_episode(self) -> np.ndarray:
        """Episode e is reset like rollout's episode e with the same seed, so an uncommanded play repeats it."""
        e = len(self.episodes)
        self.episodes.append(Episode(e, episode_seed(self.seed, e)))
        self.agent.cancel()
        self.attributes = np.full(len(self.env.attribute_names), np.nan)
        return self.env.reset(self.episodes[-1].seed)

    @property
    def current(self) -> Episode:
        return self.episodes[-1]

    def command(self, name: str, steps: int | None = None, key: str | None = None) -> None:
        """Give command ``name`` now (it acts from this step on) and log it."""
        self.agent.trigger(name, steps)
        now = time.time()
        self.log.append(
            {
                "command": name,
                "key": key,
                "episode": self.current.episode,
                "step": self.current.steps,
                "hold": None if self.agent.remaining >= SUSTAINED else self.agent.remaining,
                "wall_time": datetime.fromtimestamp(now, UTC).isoformat(timespec="milliseconds"),
                "elapsed_s": round(now - self.started, 3),
            }
        )
        self.current.commands += 1

    def reset(self, why: str = "reset") -> None:
        self.current.ended = why
        self.obs = self._new_episode()

    def step(self) -> bool:
        """One step of the current episode; True when it ended (the env's end or ``steps`` reached)."""
        ep = self.current
        action = self.agent.act(self.obs)
        self.obs, reward, done, _ = self.env.step(action)
        self.attributes = self.env.attributes()
        row = {
            "episode": ep.episode, "step": ep.steps, "attributes": self.attributes, "actions": action, "reward": reward,
            "command": self.agent.names.index(self.agent.applied) if self.agent.applied else -1,
            "edits": self.agent.last_edits,
        }  # fmt: skip
        for k, v in row.items():
            self.rows[k].append(v)
        ep.steps += 1
        ep.reward += reward
        if done or ep.steps >= self.steps:
            ep.ended = "done" if done else "steps"
            return True
        return False


TRACE_KEYS = ("episode", "step", "attributes", "actions", "reward", "command", "edits")
TRACE_DTYPES = {"episode": np.int64, "step": np.int64, "attributes": np.float64, "actions": np.float32,
                "reward": np.float64, "command": np.int64, "edits": np.float32}  # fmt: skip


def traces(game: Game) -> dict[str, np.ndarray]:
    """The per-step arrays (docs/play.md), one row per step played, episodes one after another."""
    n_attr, n_act, n_edit = len(game.env.attribute_names), game.env.action_low.size, len(game.agent.neurons)
    empty = {"attributes": (0, n_attr), "actions": (0, n_act), "edits": (0, n_edit)}
    arrays = {
        k: np.asarray(v, TRACE_DTYPES[k]) if v else np.zeros(empty.get(k, (0,)), TRACE_DTYPES[k]) for k, v in game.rows.items()
    }
    arrays.update(
        attribute_names=np.array(game.env.attribute_names),
        command_names=np.array(game.agent.names),
        edit_neurons=np.array(game.agent.neurons),
    )
    return arrays


def save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez`` with fixed zip timestamps, so identical plays give identical files byte for byte."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, array in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asanyarray(array), allow_pickle=False)
            zf.writestr(zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)), buf.getvalue(), zipfile.ZIP_DEFLATED)


# --------------------------------------------------------------------------------------------- records
@dataclass
class Setup:
    """What a play was asked to do: everything its record names besides what happened."""

    env_spec: str
    env_kwargs: dict
    policy_spec: str
    commands_path: Path
    seed: int
    steps: int
    script_path: Path | None = None


def record(game: Game, setup: Setup, mode: str, policy: Policy, traces_path: Path) -> dict:
    """The run record (docs/play.md). Only ``started``, ``finished``, ``wall_time`` and ``elapsed_s`` vary between
    identical plays."""
    return {
        "xneuron_play": RECORD_FORMAT,
        "mode": mode,
        "env": setup.env_spec,
        "env_kwargs": setup.env_kwargs,
        "policy": setup.policy_spec,
        "policy_fingerprint": policy.fingerprint,
        "commands_file": str(setup.commands_path),
        "commands_sha256": file_fingerprint(setup.commands_path),
        "script": str(setup.script_path) if setup.script_path else None,
        "script_sha256": file_fingerprint(setup.script_path) if setup.script_path else None,
        "seed": setup.seed,
        "steps": setup.steps,
        "started": datetime.fromtimestamp(game.started, UTC).isoformat(timespec="seconds"),
        "finished": datetime.now(UTC).isoformat(timespec="seconds"),
        "human_involvement": len(game.log),
        "episodes": [vars(e) for e in game.episodes],
        "commands_given": game.log,
        "traces": traces_path.name,
    }


def record_paths(record_path: Path | None, commands: CommandsFile) -> tuple[Path, Path]:
    """The record and traces files: ``record_path`` (traces beside it as .npz), else beside the commands' store."""
    if record_path is None:
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        folder = Path(f"{commands.store}.plays") if commands.store else Path("plays")
        record_path = folder / f"play-{stamp}.json"
        k = 1
        while record_path.exists():
            record_path, k = folder / f"play-{stamp}-{k}.json", k + 1
    record_path = Path(record_path)
    if record_path.is_dir():
        raise XNeuronError(f"{setting('record', record_path)} is a directory; give a file name, e.g. {record_path}/play.json")
    return record_path, record_path.with_suffix(".npz")


def write(game: Game, setup: Setup, mode: str, policy: Policy, record_path: Path, traces_path: Path) -> dict:
    """Write the traces, then the record that names them."""
    record_path.parent.mkdir(parents=True, exist_ok=True)
    save_npz(traces_path, traces(game))
    rec = record(game, setup, mode, policy, traces_path)
    record_path.write_text(json.dumps(rec, indent=2) + "\n")
    return rec


# ------------------------------------------------------------------------------------------------ plays
def open_play(setup: Setup, render: bool) -> tuple[Env, Policy, CommandsFile, CommandedAgent]:
    """The env (rendering if asked), the policy and the checked commands."""
    commands = load_commands(setup.commands_path)
    kwargs = dict(setup.env_kwargs)
    if render:  # the GL back end is chosen once, by the command (MUJOCO_GL)
        kwargs.setdefault("render_mode", "rgb_array")
    env, policy = open_pair(setup.env_spec, kwargs, setup.policy_spec)
    try:
        check_fits(commands, str(setup.commands_path), setup.env_spec, policy)
    except XNeuronError:
        env.close()
        raise
    return env, policy, commands, CommandedAgent(policy, commands)


def play_script(setup: Setup, record_path: Path | None = None) -> tuple[dict, Path, Path]:
    """Play one episode of ``setup.steps`` steps with the script's commands, no window. Returns the record and
    the record and traces paths."""
    if setup.steps < 1:
        raise XNeuronError(f"{setting('steps')} must be at least 1")
    env, policy, commands, agent = open_play(setup, render=False)
    try:
        schedule = load_script(setup.script_path, commands, setup.steps)
        rec_path, tr_path = record_paths(record_path, commands)
        game = Game(env, agent, setup.seed, setup.steps)
        starts = {start: (name, end - start) for name, start, end in schedule}
        for t in range(setup.steps):
            if t in starts:
                game.command(starts[t][0], steps=starts[t][1])
            if game.step():
                break
        return write(game, setup, "script", policy, rec_path, tr_path), rec_path, tr_path
    finally:
        env.close()


# ------------------------------------------------------------------------------------------------- live
PANEL_LINE = 18  # overlay line height, px
CELL_WIDTH = 240  # px per "name value unit" cell of the attribute lines


class LivePlayer:
    """The pygame window: command keys steer, ``r`` resets, ``q``/Esc quit; an overlay shows what is on.

    ``tick`` is one step (events, then the policy's step, then the frame), so a caller, or a test posting
    pygame events, decides exactly at which step each key arrives.
    """

    def __init__(self, setup: Setup, fps: float | None = None, record_path: Path | None = None) -> None:
        import pygame

        self.pg, self.setup = pygame, setup
        self.env, self.policy, self.commands, agent = open_play(setup, render=True)
        self.record_path, self.traces_path = record_paths(record_path, self.commands)
        self.game = Game(self.env, agent, setup.seed, setup.steps)
        self.keys = {c.key: name for name, c in self.commands.commands.items()}
        self.fps = (self.env.real_time_fps() or 30.0) if fps is None else fps
        self.running = True
        pygame.display.init()  # display and font only: pygame.init() would also open (absent) audio devices
        pygame.font.init()
        frame = self.frame()
        self.per_line = max(1, frame.shape[1] // CELL_WIDTH)
        self.panel = PANEL_LINE * (3 + -(-len(self.env.attribute_names) // self.per_line))
        self.screen = pygame.display.set_mode((frame.shape[1], frame.shape[0] + self.panel))
        pygame.display.set_caption(f"xneuron play: {setup.env_spec}")
        self.font = pygame.font.Font(None, 20)
        self.clock = pygame.time.Clock()
        self.draw(frame)

    def frame(self) -> np.ndarray:
        """The env's rgb frame (H, W, 3); a one-line error if it cannot render off-screen."""
        try:
            return self.env.frame()
        except XNeuronError as exc:
            raise XNeuronError(f"{exc.args[0]}; or play a {setting('script')} without a window") from None

    def handle(self, event) -> None:
        pg = self.pg
        if event.type == pg.QUIT:
            self.running = False
        elif event.type == pg.KEYDOWN:
            key = pg.key.name(event.key)
            if key in ("q", "escape"):
                self.running = False
            elif key == "r":
                self.game.reset()
            elif key in self.keys:
                name = self.keys[key]
                if self.game.agent.active == name and self.game.agent.commands.commands[name].sustained:
                    self.game.agent.cancel()  # a sustained command's key toggles it off
                else:
                    self.game.command(name, key=key)

    def tick(self) -> bool:
        """Handle the pending events, play one step, show it. False once the player quit."""
        for event in self.pg.event.get():
            self.handle(event)
        if not self.running:
            return False
        if self.game.step():
            self.game.reset(self.game.current.ended)
        self.draw(self.frame())
        if self.fps:
            self.clock.tick(self.fps)
        return True

    def draw(self, frame: np.ndarray) -> None:
        pg, screen = self.pg, self.screen
        screen.fill((20, 20, 24))
        screen.blit(pg.surfarray.make_surface(frame.swapaxes(0, 1)), (0, 0))
        for k, text in enumerate(self.overlay()):
            color = (255, 210, 80) if k == 0 and self.game.agent.active else (230, 230, 230)
            screen.blit(self.font.render(text, True, color), (8, frame.shape[0] + 4 + k * PANEL_LINE))
        pg.display.flip()

    def overlay(self) -> list[str]:
        """The panel's lines: the active command, the keys, then the current attributes as many to a line as fit."""
        g, agent = self.game, self.game.agent
        left = "held" if agent.remaining >= SUSTAINED // 2 else f"{agent.remaining} steps left"
        active = f"{agent.active} ({left})" if agent.active else "none"
        lines = [
            f"episode {g.current.episode}  step {g.current.steps}  command: {active}  commands given: {len(g.log)}",
            "  ".join(f"[{c.key}] {n}" for n, c in self.commands.commands.items()) + "  [r] reset  [q] quit",
        ]
        cells = [
            f"{n} {v:+.3f} {u}".rstrip() for n, v, u in zip(self.env.attribute_names, g.attributes, self.env.attribute_units)
        ]
        n = self.per_line
        lines += ["    ".join(cells[k : k + n]) for k in range(0, len(cells), n)]
        return lines

    def close(self) -> dict:
        """Quit the window and the env; write the record and traces."""
        self.game.current.ended = self.game.current.ended or "quit"
        try:
            return write(self.game, self.setup, "live", self.policy, self.record_path, self.traces_path)
        finally:
            self.pg.quit()
            self.env.close()

    def run(self) -> dict:
        """Play until the player quits (Ctrl-C too); the record is written either way."""
        try:
            while self.tick():
                pass
        except KeyboardInterrupt:
            pass
        finally:
            rec = self.close()
        return rec


def play_live(setup: Setup, fps: float | None = None, record_path: Path | None = None) -> tuple[dict, Path, Path]:
    """Open the window and play until the player quits. Returns the record and the record and traces paths."""
    player = LivePlayer(setup, fps, record_path)
    return player.run(), player.record_path, player.traces_path
