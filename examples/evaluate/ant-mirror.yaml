# Table I on a body-frame walk-forward quadruped that can be steered both ways (issue 28; docs/policies.md,
# `ant-mirror`): ant-bodyframe's body, observation and reward, distilled into a mirror-equivariant actor, so every
# neuron has a twin with the mirrored effect. The twins row locates with `locate --twins` (docs/method.md, "Twins").
# Its quality target is not met: alone it reaches the course's first checkpoint in few episodes (docs/policies.md).
name: ant-mirror
env: gym:xneuron/AntBodyFrame-v0
policy: checkpoints/ant-mirror-distilled.zip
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
  tune: {start: 50, duration: end, candidates: 12}  # its sustained turn pair ranks 4th to 11th on three roundings (docs/precise-edits.md)
  pid: {method: Policy Dissection}
  episodes: 10
  seed: 7
  video: X-neuron w=1 twins
