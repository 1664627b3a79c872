"""zenohd is pinned to the Python package's release (issue 15, item 4), and the check says so."""

from __future__ import annotations

import re
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest

from transport.zenohd import ZENOHD_VERSION, find_zenohd, router_command, version_problem

ROOT = Path(__file__).parents[2]


def test_the_makefile_builds_the_pinned_zenohd_of_the_installed_package() -> None:
    makefile = (ROOT / "Makefile").read_text()
    pinned = re.search(r"^ZENOHD_VERSION := (\S+)$", makefile, re.MULTILINE)
    assert pinned is not None and pinned.group(1) == ZENOHD_VERSION
    assert version_problem(ZENOHD_VERSION, version("eclipse-zenoh")) is None


def test_the_check_names_a_mismatch() -> None:
    assert version_problem("1.10.2", "1.10.0") is None  # patch releases interoperate
    problem = version_problem("1.9.0", "1.10.2")
    assert problem is not None and "zenohd 1.9.0 does not match eclipse-zenoh 1.10.2" in problem
    with pytest.raises(ValueError, match="python or zenohd"):
        router_command("rust", "x.json5")


@pytest.mark.skipif(find_zenohd() is None, reason="zenohd is not installed (make zenohd)")
def test_the_installed_zenohd_passes_the_check() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "transport.zenohd", "--check"], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    assert f"matches eclipse-zenoh {version('eclipse-zenoh')}" in done.stdout
