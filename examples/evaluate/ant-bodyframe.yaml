# Table I on a body-frame walk-forward quadruped (`make reproduce`; docs/evaluate.md): the bundled ant-bodyframe
# never sees which way it faces (xneuron_cli/envs/mujoco/ant_bodyframe.py), as the paper's ANYmal, and was rewarded
# for walking forward only. The graded turns and stop are located, tuned as sustained edits and held by the
# course's commander.
name: ant-bodyframe
env: gym:xneuron/AntBodyFrame-v0
policy: ant-bodyframe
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
  - {name: Policy Dissection, kind: dissect}
  - {name: PD faithful, kind: dissect, faithful: true}
  - {name: random, kind: random, draws: 3}
  - {name: X-neuron w=1 secant, window: 1, search: secant}
  # Screening (docs/method.md): the w = 1 row again, from `intervene --screen 32` aimed at these behaviours
  - {name: X-neuron w=1 screened, window: 1, screen: 32}
  # Units beyond neurons (docs/method.md, "Units"): sparse-autoencoder features, the behaviour's own steering
  # vectors, and their control, random directions; the same search and held-out judging
  - {name: X-feature w=1, window: 1, units: features}
  - {name: steering vector w=1, window: 1, units: steering}
  - {name: random direction, kind: random, draws: 3, units: random}
top: 10
edit: {start: 50, duration: 10, episodes: 4, max_iterations: 8, tolerance: 0.1, heldout: 8}
# the X-feature rows' autoencoders at 2x, not the `features` command's 4x (why: docs/method.md, "Units")
features: {expansion: 2}
# Table I: 3 checkpoints (8 m ahead, then 10 m at 53 deg to the right, then 8 m straight on), 10 episodes.
# Each method's five commands (gentle and sharp turns each way, stop) are re-tuned as sustained edits from
# step 50 to the rollout's end; the commander holds a turn while the bearing error asks for it. PD also runs
# in its tracking mode: a heading PID overwriting its turn-left neuron.
course:
  methods: [X-neuron w=1, Policy Dissection, random]  # random: the control (a re-tuned random neuron)
  commands: {turn_left: turn_left_gentle, turn_left_sharp: locomotion_turn_left, turn_right: turn_right_gentle,
             turn_right_sharp: locomotion_turn_right, stop: stop}
  tune: {start: 50, duration: end, candidates: 5}
  pid: {method: Policy Dissection}
  episodes: 10
  seed: 7
  video: X-neuron w=1
