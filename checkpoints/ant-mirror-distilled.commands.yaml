# Made by `xneuron commands --store STORE --from-edits turn_left_gentle locomotion_turn_left turn_right_gentle locomotion_turn_right stop`
# on the rollout of docs/policies.md ("The twins steer it both ways"), the names renamed to the course roles.
env: gym:xneuron/AntBodyFrame-v0
policy_fingerprint: f3d3c6458e21e5015dcb09695046e0defc596686fe3649d9e389e610fe3619da
store: runs/ant-mirror-distilled
commands:
  turn_left:
    key: '1'
    edits:
    - neuron: 0:181
      value: 7.037839048370796
      mode: add
    hold: 150
    sustained: true
    description: 'edit/turn_left_gentle of store: 0:181 += 7.038'
  turn_left_sharp:
    key: '2'
    edits:
    - neuron: 0:181
      value: 16.399789707475087
      mode: add
    hold: 150
    sustained: true
    description: 'edit/locomotion_turn_left of store: 0:181 += 16.4'
  turn_right:
    key: '3'
    edits:
    - neuron: 0:53
      value: 6.400781970052776
      mode: add
    hold: 150
    sustained: true
    description: 'edit/turn_right_gentle of store: 0:53 += 6.401'
  turn_right_sharp:
    key: '4'
    edits:
    - neuron: 0:53
      value: 9.724014770108905
      mode: add
    hold: 150
    sustained: true
    description: 'edit/locomotion_turn_right of store: 0:53 += 9.724'
  stop:
    key: '5'
    edits:
    - neuron: 0:229
      value: 4.099947426868772
      mode: add
    hold: 150
    sustained: true
    description: 'edit/stop of store: 0:229 += 4.1'
