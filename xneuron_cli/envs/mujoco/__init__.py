"""MuJoCo envs: any gymnasium MuJoCo env with attributes read from the simulator and lockstep branches (``env``),
the C step those branches use (``batch``, ``_branches.c``), the body-frame Ant (``ant_bodyframe``) and the
orientation formulas they share (``quaternion``)."""
