# Jump: move the root body up (vertical velocity up), for any MuJoCo body.
name: jump
description: upward velocity of the root body
delta:
  vel_z: 0.5        # m/s, along the root body's own up axis (vertical when it is level)

# Judged over the 10 steps from the edit's start (docs/evaluate.md): upward velocity reaches at least
# 0.25 m/s above the unedited run's at some step, and the body does not fall.
success:
  steps: 10
  criteria:
    - {attribute: vel_z, reach: 0.25}
  no_failure: true
