"""xneuron: interpret, locate and edit the neurons of trained reinforcement-learning policies (X-neuron)."""

__version__ = "0.1.0"
