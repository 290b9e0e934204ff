"""Table I on one policy and one commands file: the original against the commands (their turns held while the
bearing error asks for them, from step ``--command-from`` for at most ``--max-hold`` steps), the same 10 course
seeds, as ``xneuron_cli.experiments.course.course`` runs them. A prototype beside the evaluate suites, for a
commands file made by hand (``xneuron commands --from-edits``, names renamed to the course's roles).

    PYTHONPATH=. .venv/bin/python scripts/course_commands.py checkpoints/ant-mirror-distilled.zip \\
        checkpoints/ant-mirror-distilled.commands.yaml --env gym:xneuron/AntBodyFrame-v0
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from xneuron_cli.commands.files import load_commands
from xneuron_cli.config import CourseRun
from xneuron_cli.experiments.course import course


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("policy")
    parser.add_argument("commands")
    parser.add_argument("--env", default="gym:xneuron/AntBodyFrame-v0")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--max-hold", type=int, default=150)
    parser.add_argument("--command-from", type=int, default=50)
    args = parser.parse_args()
    torch.set_num_threads(1)
    start = time.perf_counter()
    run = CourseRun(episodes=args.episodes, max_hold=args.max_hold, command_from=args.command_from)
    rows = course(args.policy, {"original": None, "X-neuron": load_commands(args.commands)}, run, env=args.env)
    for r in rows:
        print(json.dumps({"method": r["method"], "checkpoints": r["checkpoints"], "success_rate": r["success_rate"], "falls": r["falls"],
                          "per_episode_checkpoints": [e["checkpoints"] for e in r["per_episode"]], "commands": r["commands"]}))
    print(f"{time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
