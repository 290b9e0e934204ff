"""Opening other people's policies runs none of their code; stores hold none; Dask across hosts over TLS."""

from __future__ import annotations

import base64
import json
import os
import pickle
import shutil
import socket
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
import yaml

from helpers import cli, messages
from xneuron_cli.errors import XNeuronError
from xneuron_cli.policies import BUNDLED, load_policy, resolve
from xneuron_cli.policies.loaders import load_sb3, load_sb3_safe

ROOT = Path(__file__).resolve().parents[1]


class _Trap:
    """Unpickling this runs ``touch <marker>``: what a booby-trapped SB3 field does."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def trapped_zip(tmp: Path, field: str, marker: Path) -> Path:
    """The bundled driving policy with ``field``'s pickle replaced by the trap (its readable text kept)."""
    source = resolve("metadrive-like")
    out = tmp / f"evil-{field}.zip"
    with zipfile.ZipFile(source) as z_in, zipfile.ZipFile(out, "w") as z_out:
        for item in z_in.namelist():
            payload = z_in.read(item)
            if item == "data":
                data = json.loads(payload)
                data[field][":serialized:"] = base64.b64encode(pickle.dumps(_Trap(marker))).decode()
                payload = json.dumps(data).encode()
            z_out.writestr(item, payload)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("field", ["policy_class", "policy_kwargs"])
def test_a_booby_trapped_zip_is_refused_everywhere_without_the_trap_firing(tmp_path, field):
    marker = tmp_path / "fired"
    evil = trapped_zip(tmp_path, field, marker)
    commands = tmp_path / "c.yaml"
    commands.write_text("commands:\n  left: {key: a, edits: [{neuron: '0:1', value: 1.0}]}\n")
    script = tmp_path / "s.yaml"
    script.write_text("- {command: left, start: 1}\n")
    suite = tmp_path / "suite.yaml"
    suite.write_text(yaml.safe_dump({
        "name": "evil", "env": "metadrive-like", "policy": str(evil), "rollout": {"episodes": 1, "steps": 20},
        "behaviours": [str(ROOT / "examples" / "targets" / "turn_left.yaml")], "methods": [{"name": "X", "window": 1}],
    }))  # fmt: skip
    runs = {
        "policies": ["policies", evil, "--env", "metadrive-like"],
        "rollout": ["rollout", "--env", "metadrive-like", "--policy", evil, "--episodes", "1", "--steps", "5", "--store", tmp_path / "s"],
        "play": ["play", "--policy", evil, "--env", "metadrive-like", "--commands", commands, "--script", script, "--steps", "5",
                 "--record", tmp_path / "r.json"],
        "evaluate": ["evaluate", suite, "--out-dir", tmp_path / "eval"],
    }
    for name, args in runs.items():
        proc = cli(*args)
        assert proc.returncode != 0, name
        assert "--trust-policy-code" in proc.stderr and "Traceback" not in proc.stderr, (name, proc.stderr)
        assert len(messages(proc.stderr)) == 1, (name, proc.stderr)
        assert not marker.exists(), f"{name} ran the file's code"
    # trusting it is explicit, and then SB3's own loader does run the trap
    cli("policies", evil, "--env", "metadrive-like", "--trust-policy-code")
    assert marker.exists()


def _saved_zips(tmp: Path) -> dict[str, tuple[Path, gym.spaces.Box]]:
    from stable_baselines3 import A2C, PPO, SAC, TD3

    env = gym.make("Pendulum-v1")
    out = {}
    for cls, kwargs in ((PPO, {"net_arch": [16, 16]}), (A2C, {}), (SAC, {"net_arch": [32, 8]}), (TD3, {"net_arch": [24, 24]})):
        path = tmp / f"{cls.__name__}.zip"
        cls("MlpPolicy", env, policy_kwargs=kwargs, seed=0).save(path)
        out[cls.__name__] = (path, env.action_space)
    return out


def test_the_safe_loader_gives_sb3s_own_actions_bit_for_bit(tmp_path):
    cases = {name: (resolve(name), None) for name in BUNDLED} | _saved_zips(tmp_path)
    for name, (path, space) in cases.items():
        if space is None:
            data = json.loads(zipfile.ZipFile(path).read("data"))["action_space"]
            low = np.array(data["low"].strip("[]").split(), float).astype(np.float32)
            space = gym.spaces.Box(low, np.array(data["high"].strip("[]").split(), float).astype(np.float32))
        safe, full = load_sb3_safe(path, space.low, space.high), load_sb3(path, space.low, space.high)
        obs = np.random.default_rng(0).normal(size=(32, safe.obs_size)).astype(np.float32) * 3
        for a, b in zip(safe.act(obs), full.act(obs)):
            np.testing.assert_array_equal(a, b, err_msg=name)
        assert safe.layer_sizes == full.layer_sizes and safe.kind == full.kind
    from stable_baselines3 import SAC

    path, space = cases["SAC"]
    obs = np.random.default_rng(1).normal(size=(8, 3)).astype(np.float32)
    np.testing.assert_array_equal(load_sb3_safe(path, space.low, space.high).act(obs)[0], SAC.load(path).predict(obs, deterministic=True)[0])


def test_torchscript_needs_trust(tmp_path):
    net = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    path = tmp_path / "m.pt"
    torch.jit.script(net).save(str(path))
    low, high = np.array([-2.0], np.float32), np.array([2.0], np.float32)
    with pytest.raises(XNeuronError, match=r"allow it with a trusting\(\) block"):
        load_policy(str(path), low, high)
    assert load_policy(str(path), low, high, trust=True).n_neurons == 8


@pytest.mark.slow
def test_a_store_holds_no_code(tmp_path):
    """Every array of a full pipeline's store has a plain numeric or boolean dtype: nothing there unpickles."""
    import zarr

    store = tmp_path / "run"
    target = ROOT / "examples" / "targets" / "turn_left.yaml"
    cli("rollout", "--env", "metadrive-like", "--policy", "metadrive-like", "--episodes", "2", "--steps", "40", "--store", store, check=True)
    for step in (["intervene", "--repeats", "1"], ["interpret"], ["locate", "--target", target], ["edit", "--target", target, "--heldout", "1"], ["dissect"]):
        cli(*step, "--store", store, check=True)
    root = zarr.open_group(str(store), mode="r")
    arrays = [a for _, a in root.arrays()] + [a for _, g in root.groups() for a in _all_arrays(g)]
    assert len(arrays) > 20
    # numbers, booleans, and the coordinates' labels as variable-length UTF-8 text (numpy's StringDType, kind T)
    assert all(a.dtype.kind in "biufT" for a in arrays), {a.path: str(a.dtype) for a in arrays if a.dtype.kind not in "biufT"}


def _all_arrays(group):
    for _, a in group.arrays():
        yield a
    for _, g in group.groups():
        yield from _all_arrays(g)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _certificates(tmp: Path) -> dict[str, Path]:
    """A self-made CA and one certificate it signed for 127.0.0.1 (openssl)."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is absent (apt-get install openssl; .ci/run installs it)")
    run = lambda *args: subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=tmp)  # noqa: E731
    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", "/CN=xneuron-test-ca")
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "node.key", "-out", "node.csr", "-subj", "/CN=127.0.0.1")
    (tmp / "ext.cnf").write_text("subjectAltName=IP:127.0.0.1\n")
    run("x509", "-req", "-in", "node.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out", "node.pem", "-days", "2", "-extfile", "ext.cnf")
    return {"ca": tmp / "ca.pem", "cert": tmp / "node.pem", "key": tmp / "node.key"}


@pytest.mark.slow
def test_dask_over_tls_gives_the_same_arrays(tmp_path):
    certs = _certificates(tmp_path)
    port = _free_port()
    tls = ["--tls-ca-file", certs["ca"], "--tls-cert", certs["cert"], "--tls-key", certs["key"]]
    dask = Path(sys.executable).with_name("dask")
    env = {**os.environ, "XNEURON_THREADS": "1"}
    scheduler = subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--protocol", "tls", *map(str, tls),
                                  "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)  # fmt: skip
    address = f"tls://127.0.0.1:{port}"
    time.sleep(3)
    worker = subprocess.Popen([dask, "worker", address, "--nthreads", "1", "--no-dashboard", *map(str, tls)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)  # fmt: skip
    try:
        time.sleep(4)
        args = ["--env", "metadrive-like", "--policy", "metadrive-like", "--episodes", "2", "--steps", "30"]
        cli("rollout", *args, "--store", tmp_path / "local", "--workers", "1", check=True)
        cli("rollout", *args, "--store", tmp_path / "remote", "--scheduler", address, *tls, check=True)
        cli("intervene", "--store", tmp_path / "local", "--repeats", "1", "--workers", "1", check=True)
        cli("intervene", "--store", tmp_path / "remote", "--repeats", "1", "--scheduler", address, *tls, check=True)
        import zarr

        for name in ("rollout/attributes", "rollout/activations", "intervene/delta"):
            np.testing.assert_array_equal(zarr.open_array(str(tmp_path / "local" / name))[:], zarr.open_array(str(tmp_path / "remote" / name))[:])
        plain = cli("intervene", "--store", tmp_path / "remote", "--repeats", "1", "--scheduler", address, "--force")
        assert plain.returncode != 0 and "needs --tls-ca-file" in plain.stderr and "Traceback" not in plain.stderr
    finally:
        worker.terminate()
        scheduler.terminate()
        worker.wait(20)
        scheduler.wait(20)


def test_an_unencrypted_scheduler_off_this_machine_is_warned_of():
    from xneuron_cli.sim.units import security

    with pytest.warns(RuntimeWarning, match="anyone who reaches it can run code"):
        assert security("tcp://192.0.2.10:8786", None) is None
    with _no_warning():
        assert security("tcp://127.0.0.1:8786", None) is None
    with pytest.raises(XNeuronError, match="are for a tls:// scheduler"):
        security("tcp://127.0.0.1:8786", {"ca_file": "x"})


class _no_warning:
    def __enter__(self):
        import warnings

        self._catch = warnings.catch_warnings(record=True)
        self.seen = self._catch.__enter__()
        warnings.simplefilter("always")
        return self

    def __exit__(self, *exc):
        self._catch.__exit__(*exc)
        assert not [w for w in self.seen if issubclass(w.category, RuntimeWarning)]
