# Turn left (yaw counter-clockwise seen from above) while keeping the gait, for any MuJoCo body.
# `yaw_rate` is the root body's angular velocity about the world's vertical, left-positive (`xneuron envs`).
# Planar bodies (Walker2d, HalfCheetah) cannot yaw; use it on 3-D ones such as Ant.
name: locomotion_turn_left
description: yaw to the left, speed unchanged
delta:
  yaw_rate: 0.5     # rad/s

# Judged over the 10 steps from the edit's start (docs/evaluate.md): the yaw rate averages at least
# 0.25 rad/s more than the unedited run's (half the target) and the body does not fall.
success:
  steps: 10
  criteria:
    - {attribute: yaw_rate, mean: 0.25}
  no_failure: true
