"""Steer the bundled driving policy through one of its neurons from Python, as the paper's Fig. 4 does.

    python examples/commanded_env.py                           # the turn-left edit `make demo` finds
    python examples/commanded_env.py runs/demo.commands.yaml   # or any commands file (xneuron commands)

The trained policy drives; from step 50 to 60 the turn_left command adds its edit to the X-neuron's
activation, and the car turns left although the policy never changes lanes on its own.
"""

import sys

from xneuron_cli.commands.gym_env import CommandedEnv
from xneuron_cli.commands.files import CommandsFile

if len(sys.argv) > 1:
    commands = sys.argv[1]
else:  # what `make demo` located and fine-tuned for examples/targets/turn_left.yaml (docs/method.md)
    commands = CommandsFile(commands={"turn_left": {"key": "left", "edits": [{"neuron": "0:87", "value": 7.634}]}})

env = CommandedEnv("metadrive-like", "metadrive-like", commands)
turn_left = env.command_names.index("turn_left")
obs, info = env.reset(seed=0)
for t in range(80):
    obs, reward, terminated, truncated, info = env.step(turn_left if 50 <= t < 60 else 0)
    a = info["attributes"]
    if t % 5 == 0 or 50 <= t < 60:
        print(f"step {t:3d}  command {info['command'] or '-':9s}  yaw rate {a['yaw_rate']:+.3f} rad/s  "
              f"lateral offset {a['lateral_offset']:+.2f} m  speed {a['speed']:.1f} m/s")
    if terminated:
        break
env.close()
