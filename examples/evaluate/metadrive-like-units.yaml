# Units beyond neurons on the driver (docs/method.md, "Units"): X-neuron and random neurons beside X-feature
# (sparse-autoencoder features), each behaviour's steering vectors and random directions, under the same search and
# held-out judging as examples/evaluate/metadrive-like.yaml. Not in `make reproduce` yet:
#     xneuron evaluate examples/evaluate/metadrive-like-units.yaml --out-dir runs/units
behaviours:
- ../targets/turn_left.yaml
- ../targets/turn_right.yaml
- ../targets/accelerate.yaml
- ../targets/decelerate.yaml
edit:
  duration: 10
  episodes: 4
  heldout: 4
  max_iterations: 8
  start: 50
  tolerance: 0.1
env: metadrive-like
methods:
- name: X-neuron w=1
  window: 1
- draws: 3
  kind: random
  name: random
- name: X-feature
  units: features
  window: 1
- name: steering vector
  units: steering
  window: 1
- draws: 3
  kind: random
  name: random direction
  units: random
name: metadrive-like-units
policy: metadrive-like
repeats: 4
rollout:
  episodes: 8
  seeds:
  - 0
  - 1
  - 2
  steps: 200
top: 10
