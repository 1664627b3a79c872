"""Processes of a meeting for the end-to-end tests: each a real console program in a subprocess
on loopback ports, with its output in a log file, stopped at the end whatever happens; and their
HTTP status pages."""

from __future__ import annotations

import json
import subprocess
import time
import urllib.request
from pathlib import Path

from launch.processes import ProcessGroup, executable
from tests.helpers.waiting import wait_for


class Procs(ProcessGroup):
    """The tests' processes: :class:`launch.processes.ProcessGroup` without ``FACECODEC_*``."""

    def __init__(self, log_dir: Path) -> None:
        super().__init__(log_dir, drop_env_prefix="FACECODEC_")


def get_json(url: str) -> object:
    with urllib.request.urlopen(url, timeout=5) as r:
        return json.loads(r.read())


def demo_data_dir(tmp_path, *corpora) -> Path:
    """A data folder where ``ensure_demo_corpus(data, name)`` finds each of these small demo
    corpora under its speaker id."""
    data = tmp_path / "data"
    for corpus in corpora:
        (data / corpus.speaker_id).mkdir(parents=True)
        (data / corpus.speaker_id / "corpus").symlink_to(Path(corpus.root).resolve())
    return data


def wait_speakers(url: str, predicate, *, timeout: float) -> dict:
    def check():
        try:
            state = get_json(url + "speakers.json")
        except OSError:
            return None
        return state if predicate(state) else None

    return wait_for(check, timeout=timeout, interval=0.05)


def meeting_up(config: Path, *, timeout: float) -> tuple[subprocess.Popen[str], dict]:
    """``facecodec-meeting up config`` in the background, until its nginx runs: the process and
    the run's ``state.json`` then (``AssertionError`` if ``up`` exits first)."""
    up = subprocess.Popen(
        [executable("facecodec-meeting"), "up", str(config)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    state_file = config.parent / "run" / "state.json"
    deadline = time.monotonic() + timeout
    state: dict = {"processes": {}}
    while time.monotonic() < deadline:
        state = json.loads(state_file.read_text()) if state_file.exists() else {"processes": {}}
        if state["processes"].get("nginx", {}).get("state") == "running":
            return up, state
        if up.poll() is not None:
            raise AssertionError(f"facecodec-meeting up exited early:\n{up.communicate()[0]}")
        time.sleep(0.3)
    up.terminate()
    raise AssertionError(f"the deployment's nginx was not running within {timeout} s: {state}")
