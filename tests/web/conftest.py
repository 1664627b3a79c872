"""The JavaScript side (web/) run by node, for tests that compare it with the Python reference."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest

WEB = Path(__file__).resolve().parents[2] / "web"


@pytest.fixture(scope="session")
def node() -> str:
    """The ``node`` executable (Node.js 20 or later), or skip saying how to get it."""
    path = shutil.which("node")
    if path is None:
        pytest.skip("Node.js is not installed (apt-get install nodejs, version 20 or later)")
    major = int(
        subprocess.run([path, "--version"], capture_output=True, text=True, check=True)
        .stdout[1:]
        .split(".")[0]
    )
    if major < 20:
        pytest.skip(f"Node.js {major} is too old: the JavaScript decoder needs 20 or later")
    return path


@pytest.fixture(scope="session")
def run_probe(node: str):
    """``run_probe(tool, *args)``: the JSON a tool of ``web/tools`` prints."""

    def run(tool: str, *args: str) -> Any:
        done = subprocess.run(
            [node, str(WEB / "tools" / tool), *args], capture_output=True, text=True, timeout=120
        )
        if done.returncode != 0:
            raise AssertionError(f"{tool} failed: {done.stderr.strip()}")
        return json.loads(done.stdout)

    return run
