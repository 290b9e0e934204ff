"""One message, two readers: the library names config fields and calls, the command line its flags and commands."""

from __future__ import annotations

import pickle
import subprocess
import sys

import pytest

from xneuron_cli.config import parse_env_kwargs
from xneuron_cli.errors import Interrupted, StaleStepError, XNeuronError, render, setting, step_call


def test_a_setting_reads_as_a_field_in_python_and_as_a_flag_on_the_command_line():
    message = f"{setting('window', 10)} is too long; use a smaller {setting('window')}, or pass {setting('force', True)}"
    assert render(message) == "window=10 is too long; use a smaller window, or pass force=True"
    assert render(message, flags=True) == "--window 10 is too long; use a smaller --window, or pass --force"


def test_python_may_say_it_its_own_way():
    message = f"allow it with {setting('trust_policy_code', True, python='a trusting() block')}"
    assert render(message) == "allow it with a trusting() block"
    assert render(message, flags=True) == "allow it with --trust-policy-code"


def test_a_step_call_reads_as_a_call_or_as_a_command():
    message = f"run `{step_call('locate', store='runs/x', target='turn_left', rest='...')}` first"
    assert render(message) == "run `locate(Store('runs/x'), target='turn_left', ...)` first"
    assert render(message, flags=True) == "run `xneuron locate --store runs/x --target turn_left ...` first"


def test_the_error_type_shows_the_library_words_and_the_cli_its_flags():
    exc = StaleStepError("intervene", "runs/x", "window: 1 stored, 2 now")
    assert str(exc).endswith("pass force=True to replace it and the steps after it, or use another store")
    from xneuron_cli.cli.app import flags_of

    assert flags_of(exc).endswith("pass --force to replace it and the steps after it, or use another --store")
    assert "\ue000" not in str(exc) and "\ue000" not in flags_of(exc)


def test_the_cli_maps_a_field_to_the_flag_its_commands_spell():
    from xneuron_cli.cli import pipeline, tools  # noqa: F401 (registers the commands)
    from xneuron_cli.cli.app import flag

    assert (flag("window"), flag("out_file"), flag("as_json"), flag("names"), flag("env_kwargs")) == (
        "--window", "--out", "--json", "--from-edits", "--env-kwargs"
    )  # fmt: skip


def test_the_same_bad_input_in_python_and_on_the_command_line(tmp_path):
    with pytest.raises(XNeuronError) as caught:
        parse_env_kwargs("[1]")
    assert str(caught.value).startswith("env_kwargs must be a JSON object")
    proc = subprocess.run([sys.executable, "-m", "xneuron_cli", "rollout", "--env", "metadrive-like", "--env-kwargs", "[1]",
                           "--store", str(tmp_path / "s")], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 1 and proc.stderr.startswith("error: --env-kwargs must be a JSON object"), proc.stderr
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("error", [
    StaleStepError("rollout", "runs/x", "episodes: 4 stored, 8 now"),
    Interrupted("intervene", 3, 8, "episode-moments"),
    XNeuronError(f"{setting('window', 10)} is too long"),
])  # fmt: skip
def test_an_error_raised_in_a_worker_process_reaches_the_parent_whole(error):
    """Work units run in other processes (``evaluate --jobs``, Dask): their errors are pickled back to the parent,
    which must get the same error, not a TypeError from rebuilding it."""
    back = pickle.loads(pickle.dumps(error))
    assert type(back) is type(error) and str(back) == str(error) and vars(back) == vars(error)
