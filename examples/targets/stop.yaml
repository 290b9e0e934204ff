# Stop: lose forward speed, for any MuJoCo body (vel_x is along the root body's own forward axis).
name: stop
description: less forward speed, no turning
delta:
  vel_x: -1.0       # m/s
