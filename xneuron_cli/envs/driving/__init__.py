"""The ``metadrive-like`` driving environment: a straight multi-lane road on highway-env.

``env.MetaDriveLikeEnv`` is the env; ``traffic`` its vehicles and road; ``adapter.DrivingEnv`` the xneuron
:class:`~xneuron_cli.envs.base.Env` that branches it; ``empty_road`` its branches on the empty road, as arrays.

The ego drives a kinematic bicycle (highway-env ``Vehicle``) with a continuous ``[acceleration, steering]``
action in [-1, 1]^2, mapped linearly (as highway-env's ``ContinuousAction``) to ``acceleration_range`` m/s^2
and ``steering_range`` rad. Unlike highway-env, a positive steering action turns LEFT, like every lateral
quantity here. Other vehicles are highway-env IDM/MOBIL vehicles; obstacles are highway-env ``Obstacle``.

Episode: the ego starts ``start`` m down the road and must reach the destination ``length`` m further on.
It ends (terminated) off road (centre beyond a road edge) or at the destination; truncated after
``max_steps`` policy steps. Collisions do not end it: the ego keeps driving (its speed drops to that of
what it hit, when that is ahead of it). ``cost`` is +1 per collision onset (one per object; a contact with
the same object within ``CONTACT_COOLDOWN`` s of the previous one is the same collision) and +1 off road.

Observation (float32, ``OBS_SIZE`` = 24; left-positive; no absolute x, so a policy generalises along the road)
    0  speed / 30 m/s
    1  heading relative to the lane / (pi/4) rad
    2  lateral offset from the current lane centre / (lane_width/2)
    3  distance from the ego centre to the left road edge / road width
    4  distance to the right road edge / road width
    5  applied steering angle / max steering
    6  applied acceleration / max acceleration
    7  yaw rate over the last step / 1 rad/s (clipped to [-1, 1])
    8  a lane exists to the left (1/0)
    9  a lane exists to the right (1/0)
    10-21  lanes [left, current, right] x [front gap, front rel. speed, rear gap, rear rel. speed]:
           gap = bumper-to-bumper distance / 100 m in [0, 1] (1: nothing within 100 m; 0 for a missing lane),
           rel. speed = (other - ego) longitudinal speed / 30 m/s in [-1, 1] (0 when nothing there);
           an object belongs to the lane its centre is in
    22-23  path sensor: front gap and rel. speed of the nearest object ahead overlapping the ego's width,
           whatever lane its centre is in (catches cut-ins and obstacles on a lane line)

Reward (per step; see ``_reward``)
    speed: 1 inside the target band ``target_speed`` (20-25 m/s), falling linearly to 0 at 0 m/s and at
        band top + 10 m/s; the band is capped by a safe following speed behind the nearest object ahead
        (current lane or path sensor), leader speed + (gap - 10 m) / 1.5 s, so following slower traffic
        earns the full speed reward and overtaking earns nothing; a leader slower than 0.5 m/s (a static
        obstacle) caps nothing, so waiting behind an obstacle earns no speed reward;
    - 0.3 (lateral offset / half lane width)^2 - 0.1 (heading / 0.2 rad)^2: stay centred and straight;
    - 10 per collision onset, - 20 off road, - 5 per lane change, + 20 at the destination
    (``REWARD_WEIGHTS``). Per step it is at most 1, so a 1000 m episode at ~21 m/s returns about 490.

Kinematic attributes (``ATTRIBUTES``): speed, acceleration (speed change over the last step / dt), applied
steering angle, heading relative to the lane, yaw rate (heading change over the last step / dt), lateral
offset from the current lane centre; left-positive (turning left gives a positive yaw rate). highway-env's
y axis points to the right of the driving direction, hence the sign flips.

Branching: ``get_state()`` deep-copies everything that evolves (road, vehicles, obstacles, RNG, counters);
``set_state()`` deep-copies it back, so one snapshot can be restored any number of times, bit-exactly.
Lockstep branches on the empty road are arrays over branches (``empty_road``), elsewhere env copies (``adapter``).

Speed
    measured figures and the command that measured them (``benchmarks/bench_driving.py``): ``docs/driving-env.md``.
"""

from xneuron_cli.envs.driving.env import (  # noqa: F401
    ATTRIBUTES, DENSITY_HEADWAY, FOLLOW_GAP, FOLLOW_TIME, OBS_SIZE, SENSOR_RANGE, SPEED_SCALE, MetaDriveLikeEnv, make_env,
)  # fmt: skip
