"""The one runner every step goes through: the step's lock, its cache check against the key it is made from, resume,
its compute, and completion, for the pipeline's steps (rollout ... edit, dissect) and the evaluation's cells alike.

A step is what it writes (``name``: its group), what its result is made from (``key``: its config and its upstream
steps' keys; the same key is a cache hit, another one a stale step), how it resumes (``units``: the ``done`` array
and its unit axes, for steps whose work units are written one by one) and ``compute``, which fills the group and
returns the attributes its completion records. :func:`run_step` is the only caller of ``Store.begin`` and
``Store.complete`` (tests/test_layout.py checks it).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zarr

from xneuron_cli.store.zarr_store import Store


@dataclass(frozen=True)
class Step:
    """One step to run into a store: its group name, the key it is cached under, what it resumes by, its compute."""

    name: str
    key: dict[str, Any]
    #: ``compute(group, status)`` with status ``"new"`` or ``"resume"``: fills ``group``; returns the attributes to record.
    compute: Callable[[zarr.Group, str], dict[str, Any] | None]
    units: tuple[str, int] | None = None


class Ran(str):
    """How a step ran: ``"cached"`` (the store held it with this key), ``"new"`` or ``"resumed"``; a ``str``, so it
    compares as one, with ``.cached``."""

    @property
    def cached(self) -> bool:
        return self == "cached"


def run_step(store: Store, step: Step, force: bool = False) -> Ran:
    """Run ``step`` into ``store`` under its lock: a cache hit returns at once; otherwise it is computed (from where a
    killed run left it, for a step with units) and marked complete after its last chunk is written."""
    with store.writing(step.name):
        group, status = store.begin(step.name, step.key, force, step.units)
        if status != "cached":
            store.complete(step.name, **(step.compute(group, status) or {}))
    return Ran("resumed" if status == "resume" else status)


def new_or_cached(ran: Ran) -> Ran:
    """``ran`` for a step without units, which reports a finished rerun of a killed one as new."""
    return Ran("new") if ran == "resumed" else ran


def ensure(store: Store, name: str, make: Callable[[], object]) -> None:
    """Run the upstream step ``name`` with its defaults (``make``) where the store has none at all, so that ``edit``
    right after ``rollout`` does the steps between; an incomplete one is left to its own resume, as its error says."""
    if name not in store.root:
        make()
        store.notes.append(f"ran {name} first, with its defaults (the store had none)")
