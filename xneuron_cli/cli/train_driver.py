"""``python -m xneuron_cli.cli.train_driver``: train the bundled ``metadrive-like`` driving policy (SB3 PPO) and
measure it (``xneuron_cli.training.driver``; ``make train-driver`` runs it)."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path


def main(argv: Sequence[str] | None = None) -> int:
    from xneuron_cli.training.driver import train_and_measure

    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="python -m xneuron_cli.cli.train_driver", description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, required=True, help="PPO environment steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True, help="where to write the SB3 .zip")
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--envs", type=int, default=4, help="parallel training envs")
    parser.add_argument("--subproc", action="store_true", help="SubprocVecEnv instead of DummyVecEnv")
    args = parser.parse_args(argv)
    report = train_and_measure(args.steps, args.seed, args.out, args.eval_episodes, args.envs, args.subproc,
                               command="python -m xneuron_cli.cli.train_driver " + shlex.join(argv))  # fmt: skip
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
