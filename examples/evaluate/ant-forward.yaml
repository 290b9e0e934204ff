# Locomotion skills of the walk-forward quadruped bundled with xneuron (`make reproduce`; docs/evaluate.md).
# The policy was rewarded for forward speed only: turning and stopping are skills it never learned.
name: ant-forward
env: gym:Ant-v5
policy: ant-forward
rollout: {episodes: 6, steps: 200, seeds: [0, 1, 2, 3]}
repeats: 4
behaviours:
  - ../targets/turn_left_gentle.yaml
  - ../targets/turn_right_gentle.yaml
  - ../targets/locomotion_turn_left.yaml
  - ../targets/locomotion_turn_right.yaml
  - ../targets/speed_up.yaml
  - ../targets/stop.yaml
  - ../targets/jump.yaml
methods:
  - {name: X-neuron w=1, window: 1}
  - {name: X-neuron w=2, window: 2}
  - {name: X-neuron w=4, window: 4}
  - {name: X-neuron w=8, window: 8}
  - {name: Policy Dissection, kind: dissect}
  # Controls (docs/evaluate.md)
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
  # Beyond the paper, on the first rollout seed
  - {name: X-neuron K=2, window: 1, neurons: 2, seeds: first}
  - {name: X-neuron K=3, window: 1, neurons: 3, seeds: first}
  - {name: X-neuron K=4, window: 1, neurons: 4, seeds: first}
  - {name: X-neuron signed, window: 1, signed: true, seeds: first}
  - {name: X-neuron std, window: 1, normalize: std, seeds: first}
top: 10
# tuned on 4 recorded episodes by the bounded search (at most 8 rounds), judged on 8 held-out ones (a walking gait judged on few episodes is a noisy verdict: docs/results-notes.md)
edit: {start: 50, duration: 10, episodes: 4, max_iterations: 8, tolerance: 0.1, heldout: 8}
# the X-feature rows' autoencoders at 2x, not the `features` command's 4x (why: docs/method.md, "Units")
features: {expansion: 2}
# Table I, as on ant-bodyframe (examples/evaluate/ant-bodyframe.yaml), for comparison: this walker sees its
# absolute orientation and was rewarded for +x speed.
course:
  methods: [X-neuron w=1, Policy Dissection, random]  # random: the control (a re-tuned random neuron)
  commands: {turn_left: turn_left_gentle, turn_left_sharp: locomotion_turn_left, turn_right: turn_right_gentle,
             turn_right_sharp: locomotion_turn_right, stop: stop}
  tune: {start: 50, duration: end, candidates: 5}
  pid: {method: Policy Dissection}
  episodes: 10
  seed: 7
