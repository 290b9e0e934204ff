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

from xneuron_cli.store.records import PER_TARGET, UPSTREAM
from xneuron_cli.store.zarr_store import Store


@dataclass(frozen=True)
class Step:
    """One step to run into a store: its group name, the key it is cached under, what it resumes by, its compute."""

    name: str
    key: dict[str, Any]
    #: ``compute(group, status)`` with status ``"new"`` or ``"resume"``: fills ``group``; returns the attributes to record.
    compute: Callable[[zarr.Group, str], dict[str, Any] | None]
    units: tuple[str, int] | None = None


def upstream_of(step: str) -> str | None:
    """The group ``step`` is made from, by the step graph (``records.UPSTREAM``)."""
    top, _, target = step.partition("/")
    up = UPSTREAM[top]
    return f"{up}/{target}" if up in PER_TARGET and target else up


def run_step(store: Store, step: Step, force: bool = False) -> str:
    """Run ``step`` into ``store`` under its lock: a cache hit returns at once; otherwise it is computed (from where a
    killed run left it, for a step with units) and marked complete after its last chunk is written. Returns how it
    ran: ``"cached"`` (the store held it with this key), ``"new"`` or ``"resumed"``, which the step's record carries
    as ``ran``."""
    with store.writing(step.name):
        group, status = store.begin(step.name, step.key, force, step.units)
        if status != "cached":
            store.complete(step.name, **(step.compute(group, status) or {}))
    return "resumed" if status == "resume" else status


def new_or_cached(ran: str) -> str:
    """``ran`` for a step without units, which reports a finished rerun of a killed one as new."""
    return "new" if ran == "resumed" else ran


def ensure_upstream(store: Store, step: str, make: Callable[[], object]) -> None:
    """Run ``step``'s upstream step with its defaults (``make``) where the store has none at all, so that ``edit``
    right after ``rollout`` does the steps between; an incomplete one is left to its own resume, as its error says."""
    name = upstream_of(step)
    if name not in store.root:
        make()
        store.notes.append(f"ran {name} first, with its defaults (the store had none)")
