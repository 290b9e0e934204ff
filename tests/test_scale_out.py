"""Scale-out and races: local worker processes, a real Dask scheduler with two workers, and write locks.

Every path must give the same arrays, bit for bit, as a one-process run.
"""

from __future__ import annotations

import os
import random
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from helpers import cli, messages, wait_until_done
from xneuron_cli.config import InterveneConfig, RolloutConfig
from xneuron_cli.method.intervene import intervene
from xneuron_cli.method.rollout import rollout
from xneuron_cli.sim.units import Runtime
from xneuron_cli.store import Store

WALKER = "gym:Walker2d-v5"


def _arrays(store: Store) -> dict[str, np.ndarray]:
    return {
        f"{step}/{name}": store.group(step)[name][:]
        for step, names in [("rollout", ["activations", "attributes", "observations"]), ("intervene", ["delta", "t0"])]
        for name in names
    }


@pytest.fixture(scope="module")
def reference(tmp_path_factory, walker_npz):
    """One-process run of the reference store."""
    store = Store(tmp_path_factory.mktemp("ref") / "run")
    rollout(store, RolloutConfig(env=WALKER, episodes=3, steps=30, seed=4), str(walker_npz), Runtime(workers=1))
    intervene(store, InterveneConfig(window=1, repeats=2), Runtime(workers=1))
    return _arrays(store)


def test_local_worker_processes_give_identical_arrays(tmp_path, walker_npz, reference):
    store = Store(tmp_path / "local")
    rollout(store, RolloutConfig(env=WALKER, episodes=3, steps=30, seed=4), str(walker_npz), Runtime(workers=2))
    intervene(store, InterveneConfig(window=1, repeats=2), Runtime(workers=2))
    for name, values in _arrays(store).items():
        np.testing.assert_array_equal(values, reference[name], err_msg=name)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture()
def dask_cluster():
    """A real `dask scheduler` and two `dask worker` processes on 127.0.0.1."""
    pytest.importorskip("distributed")
    from distributed import Client

    address = f"tcp://127.0.0.1:{_free_port()}"
    port = address.rsplit(":", 1)[1]
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    scheduler = subprocess.Popen(
        [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", port, "--no-dashboard"], **quiet
    )
    workers = [
        subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1", "--no-dashboard",
             "--host", "127.0.0.1", "--no-nanny"],
            **quiet,
        )  # fmt: skip
        for _ in range(2)
    ]
    try:
        with Client(address, timeout="60s") as client:
            client.wait_for_workers(2, timeout=120)
        yield address, workers
    finally:
        for proc in [*workers, scheduler]:
            proc.kill()
            proc.wait()


@pytest.mark.slow
def test_dask_scheduler_gives_identical_arrays_and_survives_a_killed_worker(tmp_path, walker_npz, reference, dask_cluster):
    address, workers = dask_cluster
    store = Store(tmp_path / "dask")
    rollout(store, RolloutConfig(env=WALKER, episodes=3, steps=30, seed=4), str(walker_npz), Runtime(scheduler=address))
    gate = tmp_path / "gate"  # the last unit waits for it: the kill lands mid-run
    run = subprocess.Popen(
        [sys.executable, "-m", "xneuron_cli.cli", "intervene", "--store", str(store.path), "--window", "1", "--repeats", "2",
         "--scheduler", address],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "XNEURON_TEST_GATE": str(gate)},
    )  # fmt: skip
    done_path = store.path / "intervene" / "done"
    wait_until_done(done_path, 1, run, timeout=180)
    assert zarr.open_array(str(done_path), mode="r")[:].sum() < 6
    workers[0].send_signal(signal.SIGKILL)  # one worker dies mid-run; its units go to the other
    gate.touch()
    out, err = run.communicate(timeout=300)
    assert run.returncode == 0, err
    assert zarr.open_array(str(done_path), mode="r")[:].sum() == 6
    for name, values in _arrays(Store(store.path)).items():
        np.testing.assert_array_equal(values, reference[name], err_msg=name)


@pytest.mark.slow
def test_unreachable_scheduler_is_one_line(tmp_path, walker_npz):
    store = tmp_path / "s"
    cli("rollout", "--env", WALKER, "--policy", walker_npz, "--episodes", "1", "--steps", "10", "--store", store, check=True)
    proc = cli("intervene", "--store", store, "--repeats", "1", "--scheduler", f"tcp://127.0.0.1:{_free_port()}")
    assert proc.returncode == 1 and messages(proc.stderr)[0].startswith("error: cannot reach the Dask scheduler")
    assert len(messages(proc.stderr)) == 1


HOLD = """
import sys, time
from xneuron_cli.store import Store
store = Store(sys.argv[1])
with store.writing("intervene"):
    print("held", flush=True)
    time.sleep(600)
"""


@pytest.mark.slow
def test_second_writer_is_refused_and_a_dead_writers_lock_is_taken_over(tmp_path, walker_npz):
    store = tmp_path / "race"
    cli("rollout", "--env", WALKER, "--policy", walker_npz, "--episodes", "1", "--steps", "10", "--store", store, check=True)
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(store)], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    refused = cli("intervene", "--store", store, "--repeats", "1", "--workers", "1")
    assert refused.returncode == 1
    assert f"intervene in {store} is being written by pid {holder.pid} on {socket.gethostname()} since " in refused.stderr
    forced = cli("rollout", "--env", WALKER, "--policy", walker_npz, "--episodes", "2", "--steps", "10", "--store", store, "--force")
    assert forced.returncode == 1 and f"cannot replace intervene in {store}: pid {holder.pid}" in forced.stderr
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    taken = cli("intervene", "--store", store, "--repeats", "1", "--workers", "1", check=True)
    assert f"note: took over the intervene lock left by pid {holder.pid}" in taken.stdout
    assert Store(store).has("intervene")


def interrupt_as_a_terminal(args: list, gate: Path, delay: float, signum: int = signal.SIGINT, done: Path | None = None) -> tuple[int, float, str]:
    """Run the command in a process group of its own, as a shell runs a foreground job, and ``delay`` s after its first
    progress line (and after the ``done`` array, if given, marks a unit) send ``signum`` to the whole group, as a
    terminal's Ctrl-C does (workers get it too).

    ``XNEURON_TEST_GATE`` holds its last unit back, so the run certainly has work left when the signal comes. Returns
    the exit code, the seconds from the signal to the exit, and stderr."""
    env = {**os.environ, "XNEURON_TEST_GATE": str(gate)}
    # a foreground job gets SIGINT's default disposition; a runner started in the background (CI) may have it ignored
    foreground = lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)  # noqa: E731
    proc = subprocess.Popen([sys.executable, "-m", "xneuron_cli.cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, start_new_session=True, preexec_fn=foreground)  # fmt: skip
    first = proc.stderr.readline()
    assert first, f"the command ended before its first progress line: {proc.communicate()}"
    if done is not None:
        wait_until_done(done, 1, proc)
    time.sleep(delay)
    sent = time.monotonic()
    os.killpg(proc.pid, signum)
    try:
        _, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise AssertionError(f"{' '.join(map(str, args))} did not exit within 30 s of the signal") from None
    return proc.returncode, time.monotonic() - sent, first + err


INTERRUPTED = re.compile(r"^interrupted: intervene has (\d+) of (\d+) episode-moments done, kept; rerun the same command to resume$")


@pytest.mark.slow
def test_ctrl_c_stops_the_workers_and_says_how_to_resume(tmp_path, walker_npz, reference):
    store = tmp_path / "int"
    rollout(Store(store), RolloutConfig(env=WALKER, episodes=3, steps=30, seed=4), str(walker_npz), Runtime(workers=1))
    args = ["intervene", "--store", store, "--window", "1", "--repeats", "2", "--workers", "2"]
    code, seconds, err = interrupt_as_a_terminal(args, tmp_path / "never", 0.0, done=store / "intervene" / "done")
    assert code == 130 and seconds < 10, (code, seconds, err)
    last = err.strip().splitlines()[-1]
    assert INTERRUPTED.match(last) and "Traceback" not in err and err.count("interrupted") == 1, err  # no worker tracebacks
    done = int(INTERRUPTED.match(last).group(1))
    assert 1 <= done == zarr.open_array(str(store / "intervene" / "done"), mode="r")[:].sum() < 6
    again = cli(*args, check=True)
    assert f"resuming: {done} of 6 episode-moments already done" in again.stdout
    for name, values in _arrays(Store(store)).items():
        np.testing.assert_array_equal(values, reference[name], err_msg=name)


GLFW_LOADED = """
import subprocess, sys
started = []
subprocess.Popen.__init__ = lambda self, args, *a, _real=subprocess.Popen.__init__, **k: (started.append(args), _real(self, args, *a, **k))[1]
from xneuron_cli.cli.app import _glfw_without_a_subprocess
if sys.argv[1] == "command":
    _glfw_without_a_subprocess()
import glfw
print(glfw.library.glfw._name, len(started))
"""


def test_the_command_imports_glfw_without_a_subprocess_a_ctrl_c_could_break(tmp_path):
    """glfw's import runs a Python child to read its library's version; Ctrl-C during it broke the child's pipe and put
    its traceback in the command's stderr (CI, 1 run in 20). The command loads the same library directly."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYGLFW_LIBRARY", "MUJOCO_GL")}
    outs = {how: subprocess.run([sys.executable, "-c", GLFW_LOADED, how], capture_output=True, text=True, env=env, check=True,
                                cwd=tmp_path).stdout.split() for how in ("library", "command")}  # fmt: skip
    assert outs["command"] == [outs["library"][0], "0"] and int(outs["library"][1]) >= 1, outs


def test_sigterm_ends_the_workers_too(tmp_path, walker_npz):
    store = tmp_path / "term"
    rollout(Store(store), RolloutConfig(env=WALKER, episodes=3, steps=30, seed=4), str(walker_npz), Runtime(workers=1))
    args = ["intervene", "--store", store, "--window", "1", "--repeats", "2", "--workers", "2"]
    code, seconds, err = interrupt_as_a_terminal(args, tmp_path / "never", 1.0, signal.SIGTERM)
    assert code == 143 and seconds < 10 and INTERRUPTED.match(err.strip().splitlines()[-1]), (code, seconds, err)


@pytest.mark.slow
def test_twenty_interrupts_at_random_moments_each_end_within_ten_seconds_and_the_run_resumes_bit_for_bit(tmp_path, walker_npz):
    rng = random.Random(3)
    roll = RolloutConfig(env=WALKER, episodes=6, steps=30, seed=5)
    calm, stormy = Store(tmp_path / "calm"), Store(tmp_path / "stormy")
    for store in (calm, stormy):
        rollout(store, roll, str(walker_npz), Runtime(workers=1))
    intervene(calm, InterveneConfig(window=2, repeats=4), Runtime(workers=1))
    args = ["intervene", "--store", stormy.path, "--window", "2", "--repeats", "4", "--workers", "2"]
    for k in range(20):
        code, seconds, err = interrupt_as_a_terminal(args, tmp_path / "never", rng.uniform(0.0, 3.0))
        assert code == 130 and seconds < 10, (k, code, seconds, err)
        assert INTERRUPTED.match(err.strip().splitlines()[-1]) and "Traceback" not in err and err.count("interrupted") == 1, (k, err)
    cli(*args, check=True)
    for name, values in _arrays(Store(stormy.path)).items():
        np.testing.assert_array_equal(values, _arrays(calm)[name], err_msg=name)


def test_a_unit_may_run_worker_processes_of_its_own(tmp_path):
    """evaluate --jobs 2 runs each suite in a worker, and a suite's course runs its parts in workers of its own."""
    from helpers import nested_unit

    from xneuron_cli.sim.units import _LIVE, run_units

    assert sorted(run_units(nested_unit, str(tmp_path), [10, 20], workers=2)) == [24, 34]
    assert not _LIVE  # every worker was stopped and forgotten


ABANDONED = """
import sys
sys.path.insert(0, sys.argv[1])
from helpers import sleepy_unit
from xneuron_cli.sim.units import run_units

units = run_units(sleepy_unit, ".", list(range(40)), workers=2)
next(units)
raise KeyboardInterrupt  # with the run's generator still held, suspended, not closed
"""


def test_workers_of_a_run_left_open_are_stopped_at_exit(tmp_path):
    """multiprocessing waits at exit for the children it started: workers of a run whose generator is still held at
    exit must be stopped before that, or the process waits for them forever."""
    proc = subprocess.run([sys.executable, "-c", ABANDONED, str(Path(__file__).parent)], capture_output=True, text=True, timeout=120,
                          cwd=tmp_path)  # fmt: skip
    assert proc.returncode != 0 and "KeyboardInterrupt" in proc.stderr
    ran = len(list(tmp_path.glob("done-*")))
    assert 1 <= ran < 10, f"{ran} of the 40 one-second units ran: the workers were not stopped at exit"
