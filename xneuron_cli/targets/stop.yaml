# Stop: lose horizontal speed, for any MuJoCo (or Box2D) walker (`speed`: world frame, any gait direction).
name: stop
description: less speed, no turning
delta:
  speed: -1.0       # m/s

# Judged as speed_up, mirrored: the speed averages at least 0.5 m/s less than the unedited run's.
success:
  steps: 10
  criteria:
    - {attribute: speed, mean: -0.5}
  no_failure: true
