"""Scale-out and races: local worker processes, a real Dask scheduler with two workers, and write locks.

Every path must give the same arrays, bit for bit, as a one-process run.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import sys

import numpy as np
import pytest
import zarr

from helpers import cli, wait_until_done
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


def test_dask_scheduler_gives_identical_arrays_and_survives_a_killed_worker(tmp_path, walker_npz, reference, dask_cluster):
    address, workers = dask_cluster
    store = Store(tmp_path / "dask")
    rollout(store, RolloutConfig(env=WALKER, episodes=3, steps=30, seed=4), str(walker_npz), Runtime(scheduler=address))
    run = subprocess.Popen(
        [sys.executable, "-m", "xneuron_cli.cli", "intervene", "--store", str(store.path), "--window", "1", "--repeats", "2",
         "--scheduler", address],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    done_path = store.path / "intervene" / "done"
    wait_until_done(done_path, 1, run, timeout=180)
    assert zarr.open_array(str(done_path), mode="r")[:].sum() < 6, "the kill should land mid-run"
    workers[0].send_signal(signal.SIGKILL)  # one worker dies mid-run; its units go to the other
    out, err = run.communicate(timeout=300)
    assert run.returncode == 0, err
    assert zarr.open_array(str(done_path), mode="r")[:].sum() == 6
    for name, values in _arrays(Store(store.path)).items():
        np.testing.assert_array_equal(values, reference[name], err_msg=name)


def test_unreachable_scheduler_is_one_line(tmp_path, walker_npz):
    store = tmp_path / "s"
    cli("rollout", "--env", WALKER, "--policy", walker_npz, "--episodes", "1", "--steps", "10", "--store", store, check=True)
    proc = cli("intervene", "--store", store, "--repeats", "1", "--scheduler", f"tcp://127.0.0.1:{_free_port()}")
    assert proc.returncode == 1 and proc.stderr.startswith("error: cannot reach the Dask scheduler")
    assert len(proc.stderr.strip().splitlines()) == 1


HOLD = """
import sys, time
from xneuron_cli.store import Store
store = Store(sys.argv[1])
with store.writing("intervene"):
    print("held", flush=True)
    time.sleep(600)
"""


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


def test_ctrl_c_stops_the_workers_and_says_how_to_resume(tmp_path, walker_npz):
    store = tmp_path / "int"
    cli("rollout", "--env", WALKER, "--policy", walker_npz, "--episodes", "6", "--steps", "30", "--store", store, "--workers", "1", check=True)
    run = subprocess.Popen(
        [sys.executable, "-m", "xneuron_cli.cli", "intervene", "--store", str(store), "--repeats", "4", "--workers", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    done_path = store / "intervene" / "done"
    wait_until_done(done_path, 1, run, timeout=180)
    run.send_signal(signal.SIGINT)
    _, err = run.communicate(timeout=180)
    assert run.returncode == 130
    assert err.strip() == "interrupted; what was written is kept, rerun the same command to resume"  # no worker tracebacks
    assert zarr.open_array(str(done_path), mode="r")[:].sum() < 24
    again = cli("intervene", "--store", store, "--repeats", "4", "--workers", "2", check=True)
    assert "resuming: " in again.stdout and Store(store).has("intervene")
