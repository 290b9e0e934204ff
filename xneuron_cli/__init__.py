"""xneuron: interpret, locate and edit the neurons of trained reinforcement-learning policies (X-neuron)."""

import os

# MuJoCo picks its GL back end once, when it is first imported: off-screen OSMesa works on any machine
# (apt-get install libosmesa6), with no display or GPU. Set MUJOCO_GL=egl (or glfw) to use another.
os.environ.setdefault("MUJOCO_GL", "osmesa")

__version__ = "0.1.0"
