"""Headless Chromium for tests that look at a page as a person would (Debian's chromium, which
``deploy/install-test-deps.sh`` installs)."""

from __future__ import annotations

import subprocess
import tempfile
from pathlib import Path

from launch.browser import find_chromium

__all__ = ["HeadlessChromium", "find_chromium"]


class HeadlessChromium:
    """One browser profile under ``tmp_path``: :meth:`dom` is the page after its scripts ran for
    ``budget_ms`` of virtual time; :meth:`screenshot` writes a PNG."""

    def __init__(self, executable: str, tmp_path: Path) -> None:
        profile = tempfile.mkdtemp(dir=tmp_path)
        self.command = [
            executable,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            f"--user-data-dir={profile}",
            "--window-size=1000,800",
        ]

    def dom(self, url: str, *, budget_ms: int = 3000) -> str:
        out = subprocess.run(
            [*self.command, f"--virtual-time-budget={budget_ms}", "--dump-dom", url],
            capture_output=True,
            text=True,
            timeout=60,
        )
        return out.stdout

    def screenshot(self, url: str, path: Path, *, budget_ms: int = 3000) -> None:
        subprocess.run(
            [*self.command, f"--virtual-time-budget={budget_ms}", f"--screenshot={path}", url],
            capture_output=True,
            timeout=60,
            check=False,
        )
