"""Judging an edited episode against its unedited twin by a behaviour's success criteria (docs/evaluate.md)."""

from __future__ import annotations

import numpy as np

from xneuron_cli.config import Success
from xneuron_cli.envs.base import attribute_change
from xneuron_cli.errors import XNeuronError


def passes(edited: np.ndarray, baseline: np.ndarray, failed: np.ndarray, success: Success, names: list[str]) -> bool:
    """Whether one edited episode ``(steps, M)`` against its unedited twin meets every criterion."""
    steps = len(edited)
    if success.no_failure and failed[:steps].any():
        return False
    for criterion in success.criteria:
        m = names.index(criterion.attribute)
        change = attribute_change(edited[:, [m]], baseline[:, [m]], [criterion.attribute])[:, 0]
        kind, value = criterion.test
        if kind == "reach":
            ok = (np.sign(value) * change).max() >= abs(value)
        elif kind == "mean":
            ok = np.sign(value) * change.mean() >= abs(value)
        elif kind == "keep_ratio":
            ok = (edited[:, m] >= value * baseline[:, m]).all()
        else:
            ok = (np.abs(change) <= value).all()
        if not ok:
            return False
    return True


def check_criteria(success: Success, names: list[str], behaviour: str) -> None:
    unknown = [c.attribute for c in success.criteria if c.attribute not in names]
    if unknown:
        raise XNeuronError(f"behaviour {behaviour}: success criterion names unknown attribute {unknown[0]!r}; the env has {', '.join(names)}")
