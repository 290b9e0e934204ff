"""The baselines X-neuron is compared with: Policy Dissection (``dissect``), frequency matching of activations and
attributes, in xneuron's reading and as the original computes it."""
