"""Behavioural commands: commands files of named neuron edits (``files``), the policy with a switchable command on
top (``agent``), ``xneuron play`` live or scripted (``play``), and a gymnasium env whose actions are commands
(``gym_env``)."""
