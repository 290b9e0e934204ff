# Drift left: keep to the left of the lane's centre (metadrive-like; sustained, the driving counterpart of a held
# turn: a held yaw rate would leave the road).
name: drift_left
env: metadrive-like
description: 0.8 m left of the lane centre while the edit is on, speed unchanged
delta:
  lateral_offset: 0.8   # m, left-positive

# Judged over the 10 steps from the edit's start (docs/evaluate.md): the lateral offset reaches 0.4 m left of the
# unedited run's, the speed stays at least 80 % of it, no collision, still on the road.
success:
  steps: 10
  criteria:
    - {attribute: lateral_offset, reach: 0.4}
    - {attribute: speed, keep_ratio: 0.8}
  no_failure: true
