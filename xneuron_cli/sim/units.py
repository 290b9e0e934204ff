"""Where work units run: in this process, in K local processes, or on a Dask distributed scheduler.

A unit (a rollout episode, an intervene episode-moment) is a top-level function of ``(store_path, unit)``
that opens the store itself, computes its result and writes it to its own zarr chunks, so units never
share a chunk and can run anywhere that sees the store's files. The caller marks each unit done as it
finishes; a unit's result depends only on the store and the unit, so where it ran never changes the
arrays.
"""

from __future__ import annotations

import atexit
import dataclasses
import functools
import json
import multiprocessing
import os
import signal
from collections.abc import Callable, Hashable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from xneuron_cli.errors import XNeuronError, setting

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


def upstream_runtime(runtime: Runtime | None) -> Runtime:
    """How an upstream step a later one runs for itself runs: where and with which policy as the later one, but
    not forced and without the later one's progress reports."""
    return dataclasses.replace(runtime or Runtime(), force=False, progress=None, on_start=None)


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


def open_cached(env: str, env_kwargs: dict, policy: str, fingerprint: str, activation: str | None = None,
                normalizer: str | None = None) -> tuple[Any, Any]:  # fmt: skip
    """The (env, policy) pair for these settings, opened once per process."""
    from xneuron_cli.sim.pair import open_pair

    key = (*_pair_key(env, env_kwargs, policy, fingerprint), activation)
    return cached(key, lambda: open_pair(env, env_kwargs, policy, activation, normalizer))


def keep_opened(env: str, env_kwargs: dict, policy: Any, pair: tuple[Any, Any]) -> None:
    """Let this process's units reuse a pair the command already opened (opening costs ~0.5 s)."""
    key = (*_pair_key(env, env_kwargs, policy.source, policy.fingerprint), None)
    if key in _OPENED:
        pair[0].close()
    else:
        _OPENED[key] = pair


def default_workers(env: str | None = None) -> int:
    """The worker processes when none are asked for: 1 for MuJoCo envs, whose lockstep branches already use every core in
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
    """Run ``fn(store_path, unit)`` for every unit; yield each unit's result as it finishes (in completion order).

    ``tls`` (``ca_file``, ``cert``, ``key``: file paths) secures a ``tls://`` scheduler connection. Closing the
    generator (an error, Ctrl-C) ends the local worker processes within a few seconds: the units they were running
    are lost, and rerun when the step resumes. ``XNEURON_TEST_GATE=FILE`` (tests only) holds the last unit back until
    FILE exists, so that a test can interrupt a run that certainly has work left.
    """
    units = list(units)
    if not units:
        return
    from xneuron_cli.policies import trusted

    fn = functools.partial(_trusting, fn, trusted())  # the command's trust in policy code goes with each unit
    calls = [fn] * len(units)
    if os.environ.get("XNEURON_TEST_GATE"):
        calls[-1] = functools.partial(_gated, os.environ["XNEURON_TEST_GATE"], fn)
    if scheduler:
        yield from _on_dask(calls, store_path, units, scheduler, tls)
    elif workers > 1 and len(units) > 1:
        yield from _in_processes(calls, store_path, units, min(workers, len(units)))
    else:
        for call, unit in zip(calls, units):
            yield call(store_path, unit)


def _trusting(fn: Callable[[str, Any], Any], trust: bool, store_path: str, unit: Any) -> Any:
    """``fn(store_path, unit)`` with the submitting command's trust in policy code (in any process)."""
    from xneuron_cli.policies import trusting

    with trusting(trust):
        return fn(store_path, unit)


def _gated(gate: str, fn: Callable[[str, Any], Any], store_path: str, unit: Any) -> Any:
    """``fn(store_path, unit)`` once the file ``gate`` exists (``XNEURON_TEST_GATE``)."""
    import time

    while not os.path.exists(gate):
        time.sleep(0.05)
    return fn(store_path, unit)


def _in_processes(calls: list[Callable], store_path: str, units: list, count: int) -> Iterator[Any]:
    """The units in ``count`` local worker processes, fed from one queue; yields results as they come back.

    Not a ``ProcessPoolExecutor``: a Ctrl-C that lands inside its bookkeeping could leave the command waiting
    forever on idle workers at exit (seen 2 runs in 8). Here the workers are plain processes that are terminated
    when the generator closes, for whatever reason, and joined with a timeout.
    """
    import queue

    context = multiprocessing.get_context("spawn")  # no fork: torch and MuJoCo state must not be inherited
    threads = max(1, default_workers() // count)
    tasks, results = context.Queue(), context.Queue()
    for index, (call, unit) in enumerate(zip(calls, units)):
        tasks.put((index, call, unit))
    for _ in range(count):
        tasks.put(None)
    for q in (tasks, results):
        q.cancel_join_thread()  # an unread queue must not hold the exit up
    # not daemons: a unit may start processes of its own (an evaluate suite's course); _LIVE ends them at exit
    procs = [context.Process(target=_worker, args=(tasks, results, store_path, threads, os.getpid())) for _ in range(count)]
    _watch(procs)
    try:
        with _signals_held():  # workers are born ignoring Ctrl-C: a terminal sends it to them too, and the command stops them
            for proc in procs:
                proc.start()
        for _ in units:
            while True:
                try:
                    ok, value = results.get(timeout=0.2)
                    break
                except queue.Empty:
                    dead = [p.exitcode for p in procs if p.exitcode not in (None, 0)]
                    if dead:
                        raise XNeuronError(f"a worker process died (exit code {dead[0]}); rerun the same command to resume "
                                           "(what was written is kept)") from None  # fmt: skip
            if not ok:
                raise value
            yield value
    finally:
        _stop(procs)
        _LIVE.difference_update(procs)
        for q in (tasks, results):
            q.close()


#: Worker processes of runs still open in this process: stopped at exit, should a run's generator outlive the command
#: (a Ctrl-C that lands in the caller's loop, not in the generator, leaves it suspended until the exit).
_LIVE: set[Any] = set()


def _watch(procs: list[Any]) -> None:
    """Keep ``procs`` in ``_LIVE``. The exit hook is registered here, after multiprocessing's own: exit hooks run last
    first, so the workers are stopped before multiprocessing waits for its children (which would wait forever)."""
    if not _watch.registered:
        atexit.register(_stop_live)
        _watch.registered = True
    _LIVE.update(procs)


_watch.registered = False  # type: ignore[attr-defined]


def _stop_live() -> None:
    _stop(list(_LIVE))
    _LIVE.clear()


def _worker(tasks: Any, results: Any, store_path: str, threads: int, parent: int) -> None:
    """A worker process: runs units from ``tasks`` until a ``None`` (or until its parent is gone: a ``kill -9`` of the
    command leaves no orphans behind); puts ``(ok, result or exception)``. Each gets its share of the cores for
    lockstep branch threads (``XNEURON_THREADS``, unless set): K processes with all cores each would oversubscribe them."""
    import queue

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    os.environ.setdefault("XNEURON_THREADS", str(threads))
    while True:
        try:
            task = tasks.get(timeout=1.0)
        except queue.Empty:
            if os.getppid() != parent:
                return
            continue
        if task is None:
            return
        _, call, unit = task
        try:
            results.put((True, call(store_path, unit)))
        except Exception as exc:  # noqa: BLE001  (the command re-raises it)
            try:
                import pickle

                pickle.dumps(exc)
            except Exception:  # noqa: BLE001
                exc = RuntimeError(f"{type(exc).__name__}: {exc}")
            results.put((False, exc))


class _signals_held:
    """Block SIGINT while worker processes start, so that they inherit it blocked (their first act ignores it),
    then deliver to this process any that arrived meanwhile."""

    def __enter__(self) -> None:
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})

    def __exit__(self, *exc: object) -> None:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _stop(procs: list[Any], grace: float = 3.0) -> None:
    """Terminate the worker processes that still run (idle ones wait on the queue), join them, kill stragglers."""
    import time

    started = [p for p in procs if p.pid is not None]  # a signal may have come before all were started
    for proc in started:
        if proc.is_alive():
            proc.terminate()
    deadline = time.monotonic() + grace
    for proc in started:
        proc.join(timeout=max(0.0, deadline - time.monotonic()))
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=1.0)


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
            raise XNeuronError(f"a tls:// scheduler needs {setting('tls_ca_file')}, {setting('tls_cert')} and {setting('tls_key')} (missing: {', '.join(missing)})")
        for k, v in tls.items():
            if not os.path.isfile(v):
                raise XNeuronError(f"{setting('tls_' + k, v)} does not exist; pass the PEM file")
        try:
            from distributed.security import Security
        except ImportError:
            raise XNeuronError(f"{setting('scheduler')} needs the `distributed` package; pip install 'xneuron_cli[dask]'") from None

        return Security(tls_ca_file=tls["ca_file"], tls_client_cert=tls["cert"], tls_client_key=tls["key"], require_encryption=True)
    if tls:
        raise XNeuronError(f"{setting('tls')} files are for a tls:// scheduler, not {scheduler}; use tls://HOST:PORT")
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
        raise XNeuronError(f"{setting('tls')} files need {setting('scheduler', 'tls://HOST:PORT')}")


def _on_dask(calls: list[Callable], store_path: str, units: list, scheduler: str, tls: dict[str, str] | None = None) -> Iterator[Any]:
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError:
        raise XNeuronError(f"{setting('scheduler')} needs the `distributed` package; pip install 'xneuron_cli[dask]'") from None
    secure = security(scheduler, tls, warn=False)  # checked (and warned of) before any work: check_scheduler
    try:
        client = Client(scheduler, timeout="10s", security=secure) if secure else Client(scheduler, timeout="10s")
    except (OSError, TimeoutError) as exc:
        raise XNeuronError(f"cannot reach the Dask scheduler at {scheduler} ({exc}); start it with `dask scheduler` or drop {setting('scheduler')}") from None
    with client:
        # retries: a unit whose worker died is run again elsewhere; it rewrites the same chunks, bit for bit
        futures = [client.submit(call, store_path, unit, pure=False, retries=3) for call, unit in zip(calls, units)]
        try:
            for future in dask_completed(futures):
                yield future.result()
        finally:  # an error or Ctrl-C: the units not yet run are not run
            client.cancel(futures)
