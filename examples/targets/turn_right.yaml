# Turn right (in metadrive-like: drift into the right lane) while keeping speed.
name: turn_right
env: metadrive-like
description: steer and yaw to the right, speed unchanged
delta:
  yaw_rate: -0.1    # rad/s
  heading: -0.05    # rad, relative to the lane
