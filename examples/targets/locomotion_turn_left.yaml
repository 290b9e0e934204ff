# Turn left (yaw counter-clockwise seen from above) while keeping the gait, for any MuJoCo body.
# Generic MuJoCo attributes (`xneuron envs`), root body frame: ang_vel_z is the yaw rate, left-positive.
# Planar bodies (Walker2d, HalfCheetah) cannot yaw; use it on 3-D ones such as Ant.
name: locomotion_turn_left
description: yaw to the left, forward speed unchanged
delta:
  ang_vel_z: 0.5    # rad/s
