# Speed up: more horizontal speed of the root body, for any MuJoCo (or Box2D) walker. `speed` is in the world
# frame and whatever the gait's direction in the body's own frame (docs/method.md, Attributes).
name: speed_up
description: more speed, no turning
delta:
  speed: 1.0        # m/s

# Judged over the 10 steps from the edit's start (docs/evaluate.md): the speed averages at least 0.5 m/s more
# than the unedited run's (half the target) and the body does not fall.
success:
  steps: 10
  criteria:
    - {attribute: speed, mean: 0.5}
  no_failure: true
