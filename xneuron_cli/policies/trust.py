"""Whether a policy file may run its own code: ``--trust-policy-code``, ``XNEURON_TRUST_POLICY_CODE=1``, or a
:func:`trusting` block; and the one-line error that names them (``loaders`` and ``normalize`` both refuse with it)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path

from xneuron_cli.errors import XNeuronError, setting

TRUST_ENV = "XNEURON_TRUST_POLICY_CODE"


_TRUST: ContextVar[bool | None] = ContextVar("xneuron_trust_policy_code", default=None)


@contextmanager
def trusting(trust: bool = True) -> Iterator[None]:
    """Within the block, policy files may (or may not) run code: what ``--trust-policy-code`` sets for a command."""
    token = _TRUST.set(trust)
    try:
        yield
    finally:
        _TRUST.reset(token)


def trusted(trust: bool | None = None) -> bool:
    """Whether policy code may run: ``trust`` if given, else the innermost :func:`trusting`, else
    ``XNEURON_TRUST_POLICY_CODE=1``."""
    if trust is not None:
        return bool(trust)
    scoped = _TRUST.get()
    return scoped if scoped is not None else os.environ.get(TRUST_ENV) == "1"


def untrusted(path: Path, why: str) -> XNeuronError:
    return XNeuronError(
        f"{path}: {why}; opening it would run code from the file: allow it with {setting('trust_policy_code', True, python='a trusting() block')} (or {TRUST_ENV}=1) if you trust its author"
    )
