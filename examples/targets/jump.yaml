# Jump: move the root body up (vertical velocity up), for any MuJoCo body.
name: jump
description: upward velocity of the root body
delta:
  vel_z: 0.5        # m/s, along the root body's own up axis (vertical when it is level)
