# Speed up while keeping the lane.
name: accelerate
env: metadrive-like
description: more speed, no steering
delta:
  acceleration: 1.0   # m/s^2
  speed: 0.5          # m/s
