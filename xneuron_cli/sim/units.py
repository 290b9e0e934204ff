"""Where work units run: in this process, in K local processes, or on a Dask distributed scheduler.

A unit (a rollout episode, an intervene episode-moment) is a top-level function of ``(store_path, unit)``
that opens the store itself, computes its result and writes it to its own zarr chunks, so units never
share a chunk and can run anywhere that sees the store's files. The caller marks each unit done as it
finishes; a unit's result depends only on the store and the unit, so where it ran never changes the
arrays.
"""

from __future__ import annotations

import functools
import json
import multiprocessing
import os
import signal
from collections.abc import Callable, Hashable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any

from xneuron_cli.errors import XNeuronError

Unit = Hashable
#: A progress callback: called with the number of work items just finished.
Progress = Callable[[int], None]


@dataclass(frozen=True)
class Runtime:
    """How a step runs, as opposed to what it computes (its config): nothing here changes a result.

    ``force`` replaces a step made with another config (and the steps after it); ``policy`` is the rollout's policy
    file if it has moved (same weights), or the in-memory :class:`~xneuron_cli.policies.Policy` the rollout was made
    with; ``progress`` and ``on_start(total=, already=)`` report the work units; ``workers`` local processes or a Dask
    ``scheduler`` (with ``tls`` files for ``tls://``) run them; ``lockstep`` False branches one at a time (the same
    results bit for bit)."""

    force: bool = False
    policy: Any = None
    progress: Progress | None = None
    on_start: Callable[..., None] | None = None
    workers: int = 1
    scheduler: str | None = None
    tls: dict[str, str] | None = None
    lockstep: bool = True


#: Per-process cache of opened (env, policy) pairs, so a worker opens them once for many units.
_OPENED: dict[Any, Any] = {}
#: Per process, the current state of each kind of run (``slot``) with its key: one run's, replaced by the next.
_CURRENT: dict[str, tuple[Any, Any]] = {}


def cached(key: Any, make: Callable[[], Any]) -> Any:
    """``make()`` once per process and key (envs and policies are costly to build, cheap to reuse)."""
    if key not in _OPENED:
        _OPENED[key] = make()
    return _OPENED[key]


def current(slot: str, key: Any, make: Callable[[], Any]) -> Any:
    """The state a run's units share in this process: ``make()`` for ``key``, kept in ``slot`` until a unit of another
    key (another run, or a rerun with other settings) replaces it."""
    held = _CURRENT.get(slot)
    if held is None or held[0] != key:
        _CURRENT[slot] = (key, make())
    return _CURRENT[slot][1]


def _pair_key(env: str, env_kwargs: dict, policy: str, fingerprint: str) -> tuple:
    return (env, json.dumps(env_kwargs, sort_keys=True), policy, fingerprint)


def open_cached(env: str, env_kwargs: dict, policy: str, fingerprint: str, activation: str | None = None) -> tuple[Any, Any]:
    """The (env, policy) pair for these settings, opened once per process."""
    from xneuron_cli.sim.pair import open_pair

    key = (*_pair_key(env, env_kwargs, policy, fingerprint), activation)
    return cached(key, lambda: open_pair(env, env_kwargs, policy, activation))


def keep_opened(env: str, env_kwargs: dict, policy: Any, pair: tuple[Any, Any]) -> None:
    """Let this process's units reuse a pair the command already opened (opening costs ~0.5 s)."""
    key = (*_pair_key(env, env_kwargs, policy.source, policy.fingerprint), None)
    if key in _OPENED:
        pair[0].close()
    else:
        _OPENED[key] = pair


def default_workers(env: str | None = None) -> int:
    """``--workers`` when not given: 1 for MuJoCo envs, whose lockstep branches already use every core in
    threads (docs/performance.md: 2 processes were 2-3x slower), else the number of cores."""
    if env and env.startswith("gym:") and _is_mujoco(env[4:]):
        return 1
    return os.cpu_count() or 1


def _is_mujoco(env_id: str) -> bool:
    import gymnasium as gym

    try:
        entry = gym.spec(env_id).entry_point
    except gym.error.Error:
        return False  # an unknown id: make_env gives the one-line error later
    return "mujoco" in str(entry)


def run_units(
    fn: Callable[[str, Any], Any], store_path: str, units: Iterable[Unit], workers: int = 1, scheduler: str | None = None,
    tls: dict[str, str] | None = None,
) -> Iterator[Any]:
    """Run ``fn(store_path, unit)`` for every unit; yield each unit as it finishes (in completion order).

    ``tls`` (``ca_file``, ``cert``, ``key``: file paths) secures a ``tls://`` scheduler connection.
    """
    units = list(units)
    if not units:
        return
    from xneuron_cli.policies import trusted

    fn = functools.partial(_trusting, fn, trusted())  # the command's trust in policy code goes with each unit
    if scheduler:
        yield from _on_dask(fn, store_path, units, scheduler, tls)
    elif workers > 1 and len(units) > 1:
        context = multiprocessing.get_context("spawn")  # no fork: torch and MuJoCo state must not be inherited
        count = min(workers, len(units))
        threads = max(1, default_workers() // count)
        pool = ProcessPoolExecutor(count, mp_context=context, initializer=_init_worker, initargs=(threads,))
        try:
            futures = [pool.submit(fn, store_path, unit) for unit in units]
            for future in as_completed(futures):
                yield future.result()
        finally:  # on an error or Ctrl-C: drop the queued units, let the running ones finish their chunk
            pool.shutdown(wait=True, cancel_futures=True)
    else:
        for unit in units:
            yield fn(store_path, unit)


def _trusting(fn: Callable[[str, Any], Any], trust: bool, store_path: str, unit: Any) -> Any:
    """``fn(store_path, unit)`` with the submitting command's trust in policy code (in any process)."""
    from xneuron_cli.policies import trusting

    with trusting(trust):
        return fn(store_path, unit)


def _init_worker(threads: int) -> None:
    """Workers leave Ctrl-C to the command, which stops them and says how to resume (no worker tracebacks).

    Each worker gets its share of the cores for lockstep branch threads (``XNEURON_THREADS``, unless set):
    K processes with all cores each would oversubscribe them.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.environ.setdefault("XNEURON_THREADS", str(threads))


def security(scheduler: str, tls: dict[str, str] | None, warn: bool = True) -> Any:
    """The ``distributed.Security`` of a connection: TLS with the given files for ``tls://``; none for ``tcp://``,
    with a one-line warning when the scheduler is not on this machine (anyone who reaches an unsecured
    scheduler can run code on its workers)."""
    import ipaddress
    import socket
    import warnings
    from urllib.parse import urlparse

    address = urlparse(scheduler)
    if address.scheme == "tls":
        missing = [k for k in ("ca_file", "cert", "key") if not (tls or {}).get(k)]
        if missing:
            raise XNeuronError(f"a tls:// scheduler needs --tls-ca-file, --tls-cert and --tls-key (missing: {', '.join(missing)})")
        for k, v in tls.items():
            if not os.path.isfile(v):
                raise XNeuronError(f"--tls-{k.replace('_', '-')} {v} does not exist; pass the PEM file")
        try:
            from distributed.security import Security
        except ImportError:
            raise XNeuronError("--scheduler needs the `distributed` package; pip install 'xneuron_cli[dask]'") from None

        return Security(tls_ca_file=tls["ca_file"], tls_client_cert=tls["cert"], tls_client_key=tls["key"], require_encryption=True)
    if tls:
        raise XNeuronError(f"--tls-* files are for a tls:// scheduler, not {scheduler}; use tls://HOST:PORT")
    host = address.hostname or ""
    try:
        local = ipaddress.ip_address(socket.gethostbyname(host)).is_loopback
    except (OSError, ValueError):
        local = False
    if address.scheme == "tcp" and not local and warn:
        warnings.warn(f"the scheduler {scheduler} is reached unencrypted and unauthenticated: anyone who reaches it can run "
                      "code on its workers; use tls:// (docs/scale-out.md)", RuntimeWarning, stacklevel=3)  # fmt: skip
    return None


def check_scheduler(scheduler: str | None, tls: dict[str, str] | None) -> None:
    """Refuse bad TLS options, and warn of an unsecured remote scheduler, before a step touches its store."""
    if scheduler:
        security(scheduler, tls)
    elif tls:
        raise XNeuronError("--tls-* files need --scheduler tls://HOST:PORT")


def _on_dask(fn: Callable, store_path: str, units: list, scheduler: str, tls: dict[str, str] | None = None) -> Iterator[Any]:
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError:
        raise XNeuronError("--scheduler needs the `distributed` package; pip install 'xneuron_cli[dask]'") from None
    secure = security(scheduler, tls, warn=False)  # checked (and warned of) before any work: check_scheduler
    try:
        client = Client(scheduler, timeout="10s", security=secure) if secure else Client(scheduler, timeout="10s")
    except (OSError, TimeoutError) as exc:
        raise XNeuronError(f"cannot reach the Dask scheduler at {scheduler} ({exc}); start it with `dask scheduler` or drop --scheduler") from None
    with client:
        # retries: a unit whose worker died is run again elsewhere; it rewrites the same chunks, bit for bit
        futures = [client.submit(fn, store_path, unit, pure=False, retries=3) for unit in units]
        for future in dask_completed(futures):
            yield future.result()
