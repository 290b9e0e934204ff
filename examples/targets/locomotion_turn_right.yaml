# Turn right (yaw clockwise seen from above) while keeping the gait, for any MuJoCo body.
# Planar bodies (Walker2d, HalfCheetah) cannot yaw; use it on 3-D ones such as Ant.
name: locomotion_turn_right
description: yaw to the right, forward speed unchanged
delta:
  ang_vel_z: -0.5   # rad/s

# Judged as locomotion_turn_left, mirrored.
success:
  steps: 10
  criteria:
    - {attribute: ang_vel_z, mean: -0.25}
  no_failure: true
