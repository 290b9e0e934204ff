# The paper's driving comparisons on the bundled driver (`make reproduce`; docs/evaluate.md explains each key).
name: metadrive-like
env: metadrive-like
policy: metadrive-like
rollout: {episodes: 8, steps: 200, seeds: [0, 1, 2]}
repeats: 4
behaviours:
  - ../targets/turn_left.yaml
  - ../targets/turn_right.yaml
  - ../targets/accelerate.yaml
  - ../targets/decelerate.yaml
methods:
  # The paper's Table II rows, every rollout seed
  - {name: X-neuron w=1, window: 1}
  - {name: X-neuron w=2, window: 2}
  - {name: X-neuron w=4, window: 4}
  - {name: X-neuron w=8, window: 8}
  - {name: Policy Dissection, kind: dissect}
  # Controls: Policy Dissection as the original computes it, random neurons from the Eq. 5 pool, and the
  # unbounded sign-flipping search of earlier versions
  - {name: PD faithful, kind: dissect, faithful: true}
  - {name: random, kind: random, draws: 3}
  - {name: X-neuron w=1 secant, window: 1, search: secant}
  - {name: X-neuron w=8 secant, window: 8, search: secant}
  # Screening (docs/method.md): the w = 1 row again, from `intervene --screen 32` aimed at these behaviours
  - {name: X-neuron w=1 screened, window: 1, screen: 32}
  # Units beyond neurons (docs/method.md, "Units"): sparse-autoencoder features, the behaviour's own steering
  # vectors, and their control, random directions; the same search and held-out judging
  - {name: X-feature w=1, window: 1, units: features}
  - {name: steering vector w=1, window: 1, units: steering}
  - {name: random direction, kind: random, draws: 3, units: random}
  # Beyond the paper (docs/results.md): sets of K neurons, signed matching, unit-free attributes; all w = 1,
  # on the first rollout seed
  - {name: X-neuron K=2, window: 1, neurons: 2, seeds: first}
  - {name: X-neuron K=3, window: 1, neurons: 3, seeds: first}
  - {name: X-neuron K=4, window: 1, neurons: 4, seeds: first}
  - {name: X-neuron signed, window: 1, signed: true, seeds: first}
  - {name: X-neuron std, window: 1, normalize: std, seeds: first}
top: 10
# tuned on 4 recorded episodes by the bounded search (at most 8 rounds), judged on 4 held-out ones
edit: {start: 50, duration: 10, episodes: 4, max_iterations: 8, tolerance: 0.1, heldout: 4}
# the X-feature rows' autoencoders at 2x, not the `features` command's 4x (why: docs/method.md, "Units")
features: {expansion: 2}
# The paper's Table II (MetaDrive, its own policy), shown beside ours.
paper:
  Policy Dissection: {turn_left: 0.4, turn_right: 0.8, accelerate: 0.6, decelerate: 0.4}
  X-neuron w=1: {turn_left: 1.0, turn_right: 1.0, accelerate: 1.0, decelerate: 0.9}
  X-neuron w=2: {turn_left: 0.9, turn_right: 0.8, accelerate: 1.0, decelerate: 0.8}
  X-neuron w=4: {turn_left: 0.4, turn_right: 1.0, accelerate: 1.0, decelerate: 0.9}
  X-neuron w=8: {turn_left: 0.2, turn_right: 1.0, accelerate: 0.8, decelerate: 0.5}
# Fig. 3: a scripted commander drives with each method's edits (xneuron_cli/experiments/commanders.py).
shared_control:
  methods: [Policy Dissection, X-neuron w=1]
  commands: {turn_left: turn_left, turn_right: turn_right, accelerate: accelerate, decelerate: decelerate}
  densities: [0, 1, 2, 3, 4, 5, 6]
  obstacles: 3
  episodes: 5
  seed: 7
