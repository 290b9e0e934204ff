# Slow down while keeping the lane.
name: decelerate
env: metadrive-like
description: less speed, no steering
delta:
  acceleration: -1.0  # m/s^2
  speed: -0.5         # m/s

# Judged as accelerate, mirrored: at least 0.5 m/s slower than the unedited run at some step.
success:
  steps: 10
  criteria:
    - {attribute: speed, reach: -0.5}
    - {attribute: heading, keep_within: 0.05}
  no_failure: true
