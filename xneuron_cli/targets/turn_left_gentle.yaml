# A gentle left turn: half the yaw rate of locomotion_turn_left, for the graded turns of the checkpoint course.
name: turn_left_gentle
description: yaw gently to the left, speed unchanged
delta:
  yaw_rate: 0.25    # rad/s, about the world's vertical, left-positive

# Judged over the 10 steps from the edit's start (docs/evaluate.md): the yaw rate averages at least 0.125 rad/s
# more than the unedited run's (half the target) and the body does not fall.
success:
  steps: 10
  criteria:
    - {attribute: yaw_rate, mean: 0.125}
  no_failure: true
