# The paper's Fig. 4: a left-turn command on from step 50 to step 60 (end exclusive).
# xneuron play --policy metadrive-like --commands COMMANDS.yaml --script examples/scripts/left-50-60.yaml --steps 100
- {command: turn_left, start: 50, end: 60}
