# Stop: lose forward speed, for any MuJoCo body (vel_x is along the root body's own forward axis).
name: stop
description: less forward speed, no turning
delta:
  vel_x: -1.0       # m/s

# Judged as speed_up, mirrored: forward speed averages at least 0.5 m/s less than the unedited run's.
success:
  steps: 10
  criteria:
    - {attribute: vel_x, mean: -0.5}
  no_failure: true
