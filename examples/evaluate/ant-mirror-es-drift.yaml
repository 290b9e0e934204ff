# An experiment, not in `make reproduce`: the ant-mirror suite on H (checkpoints/ant-mirror-es-drift.zip,
# docs/distill-notes.md, "G and H"), the ES search that pays for the turn. At generation 80 it turns at 1.8 deg/s
# (the student 3.1) and reaches the first checkpoint alone in 0.68 of fresh episodes; the target is 0.8, so this
# is not its Table I. The same settings as the student's suite (ant-mirror.yaml). Three draws (distill-notes, "The
# suite on generation 80"): X-neuron w=1 2.6 / 3, success 0.8 on this machine's rounding (Policy Dissection 2.8),
# 3.0 / 1.0 under MKL_CBWR=COMPATIBLE and 2.9 / 0.9 under XNEURON_NUDGE=1e-12, with no fall.
#   xneuron evaluate examples/evaluate/ant-mirror-es-drift.yaml --out-dir runs/h-suite --markdown runs/h-suite/table.md
name: ant-mirror-es-drift
env: gym:xneuron/AntBodyFrame-v0
policy: checkpoints/ant-mirror-es-drift.zip
rollout: {episodes: 6, steps: 200, seeds: [0, 1, 2, 3]}
repeats: 4
behaviours:
  - ../targets/turn_left_gentle.yaml
  - ../targets/locomotion_turn_left.yaml
  - ../targets/turn_right_gentle.yaml
  - ../targets/locomotion_turn_right.yaml
  - ../targets/stop.yaml
methods:
  - {name: X-neuron w=1, window: 1}
  - {name: X-neuron w=1 twins, window: 1, twins: true}
  - {name: Policy Dissection, kind: dissect}
  - {name: random, kind: random, draws: 3}
top: 10
edit: {start: 50, duration: 10, episodes: 4, max_iterations: 8, tolerance: 0.1, heldout: 8}
# Table I as on ant-bodyframe (examples/evaluate/ant-bodyframe.yaml): 3 checkpoints, 10 episodes, each method's five
# commands re-tuned as sustained edits from step 50; PD also in its tracking mode (a heading PID on its turn neuron).
course:
  methods: [X-neuron w=1 twins, X-neuron w=1, Policy Dissection, random]  # random: the control (a re-tuned random neuron)
  commands: {turn_left: turn_left_gentle, turn_left_sharp: locomotion_turn_left, turn_right: turn_right_gentle,
             turn_right_sharp: locomotion_turn_right, stop: stop}
  tune: {start: 50, duration: end, candidates: 12}  # as in ant-mirror.yaml
  pid: {method: Policy Dissection}
  episodes: 10
  seed: 7
  video: X-neuron w=1 twins
