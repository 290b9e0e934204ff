# Cruise faster: a sustained speed-up on metadrive-like (edit it with --duration end).
name: cruise_faster
env: metadrive-like
description: 2 m/s faster while the edit is on, keeping the lane
delta:
  speed: 2.0          # m/s

# Judged over the 10 steps from the edit's start (docs/evaluate.md): the speed averages at least 1 m/s above the
# unedited run's, the heading stays within 0.05 rad of it, no collision, still on the road.
success:
  steps: 10
  criteria:
    - {attribute: speed, mean: 1.0}
    - {attribute: heading, keep_within: 0.05}
  no_failure: true
