# Turn left (in metadrive-like: drift into the left lane) while keeping speed.
# delta: the desired mean change of each attribute while the edit is on, in the attribute's units;
# attributes not named here should not change. Lateral quantities are left-positive.
name: turn_left
env: metadrive-like
description: steer and yaw to the left, speed unchanged
delta:
  yaw_rate: 0.1     # rad/s
  heading: 0.05     # rad, relative to the lane

# How `xneuron evaluate` judges the behaviour (docs/evaluate.md): over the 10 steps from the edit's start,
# the heading ends up at least 0.05 rad (2.9 deg) left of the unedited run's at some step, the speed stays at
# least 80 % of the unedited speed, and the car neither collides nor leaves the road.
success:
  steps: 10
  criteria:
    - {attribute: heading, reach: 0.05}
    - {attribute: speed, keep_ratio: 0.8}
  no_failure: true
