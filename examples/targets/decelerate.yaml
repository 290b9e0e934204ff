# Slow down while keeping the lane.
name: decelerate
env: metadrive-like
description: less speed, no steering
delta:
  acceleration: -1.0  # m/s^2
  speed: -0.5         # m/s
