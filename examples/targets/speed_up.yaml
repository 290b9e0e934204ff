# Speed up: more forward speed, for any MuJoCo body (vel_x is along the root body's own forward axis).
name: speed_up
description: more forward speed, no turning
delta:
  vel_x: 1.0        # m/s
