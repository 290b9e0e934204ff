# Speed up: more forward speed, for any MuJoCo body (vel_x is along the root body's own forward axis).
name: speed_up
description: more forward speed, no turning
delta:
  vel_x: 1.0        # m/s

# Judged over the 10 steps from the edit's start (docs/evaluate.md): forward speed averages at least 0.5 m/s
# more than the unedited run's (half the target) and the body does not fall.
success:
  steps: 10
  criteria:
    - {attribute: vel_x, mean: 0.5}
  no_failure: true
