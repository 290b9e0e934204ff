"""The version of xneuron: the store records it beside its format."""

__version__ = "0.2.0"
