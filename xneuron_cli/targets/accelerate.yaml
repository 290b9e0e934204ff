# Speed up while keeping the lane.
name: accelerate
env: metadrive-like
description: more speed, no steering
delta:
  acceleration: 1.0   # m/s^2
  speed: 0.5          # m/s

# Judged over the 10 steps from the edit's start (docs/evaluate.md): the speed gets at least 0.5 m/s above
# the unedited run's at some step, the heading stays within 0.05 rad of it, no collision, still on the road.
success:
  steps: 10
  criteria:
    - {attribute: speed, reach: 0.5}
    - {attribute: heading, keep_within: 0.05}
  no_failure: true
