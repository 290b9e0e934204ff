"""The X-neuron method, the paper in order: ``rollout`` (record activations and attributes), ``intervene`` (the causal
effect of a one-step intervention on each neuron), ``interpret`` (Impact Factor, Preference Vector and Factor),
``locate`` (the neuron, or set, whose preference matches a target) and ``edit`` (the value that makes the agent do
it: ``search`` finds it, ``runner`` runs the edited closed loops)."""
