# Cruise slower: a sustained slow-down on metadrive-like (edit it with --duration end).
name: cruise_slower
env: metadrive-like
description: 3 m/s slower while the edit is on, keeping the lane
delta:
  speed: -3.0         # m/s

# Judged over the 10 steps from the edit's start (docs/evaluate.md): the speed averages at least 1.5 m/s below
# the unedited run's, the heading stays within 0.05 rad of it, no collision, still on the road.
success:
  steps: 10
  criteria:
    - {attribute: speed, mean: -1.5}
    - {attribute: heading, keep_within: 0.05}
  no_failure: true
