# Turn right (in metadrive-like: drift into the right lane) while keeping speed.
name: turn_right
env: metadrive-like
description: steer and yaw to the right, speed unchanged
delta:
  yaw_rate: -0.1    # rad/s
  heading: -0.05    # rad, relative to the lane

# Judged as turn_left, mirrored (docs/evaluate.md).
success:
  steps: 10
  criteria:
    - {attribute: heading, reach: -0.05}
    - {attribute: speed, keep_ratio: 0.8}
  no_failure: true
