# Turn left (in metadrive-like: drift into the left lane) while keeping speed.
# delta: the desired mean change of each attribute while the edit is on, in the attribute's units;
# attributes not named here should not change. Lateral quantities are left-positive.
name: turn_left
env: metadrive-like
description: steer and yaw to the left, speed unchanged
delta:
  yaw_rate: 0.1     # rad/s
  heading: 0.05     # rad, relative to the lane
