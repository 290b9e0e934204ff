"""MuJoCo envs: any gymnasium MuJoCo env with attributes read from the simulator and lockstep branches (``env``),
the C step those branches use (``batch``, ``_branches.c``), and the body-frame Ant (``ant_bodyframe``)."""
