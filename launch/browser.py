"""A meeting page in Debian's headless Chromium, driven from Python (the browser tests and
``make bench-browser``): ``web/tools/drive.mjs`` runs playwright-core against ``/usr/bin/chromium``
(nothing downloads a browser) and answers one JSON line per request."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path
from types import TracebackType
from typing import Any

__all__ = ["BrowserError", "BrowserPage", "find_chromium"]

WEB = Path(__file__).resolve().parents[1] / "web"


class BrowserError(RuntimeError):
    """The page or the browser failed; the message says what it answered."""


def find_chromium() -> str | None:
    """Debian's Chromium (``deploy/install-test-deps.sh`` installs it), or ``None``."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


class BrowserPage:
    """One page at ``url`` in a fresh headless Chromium; :meth:`eval` runs an expression in it.

    Parameters
    ----------
    url
        The page (its certificate is not checked: test deployments use their own CA).
    console_log
        Where the page's console and the driver's messages go.
    """

    def __init__(self, url: str, *, console_log: Path, timeout_s: float = 60.0) -> None:
        chromium = find_chromium()
        node = shutil.which("node")
        if chromium is None or node is None:
            raise FileNotFoundError(
                "the browser page needs Debian's chromium and Node.js (deploy/install-test-deps.sh)"
            )
        self.timeout_s = timeout_s
        self._log = console_log.open("a")
        self._proc = subprocess.Popen(
            [node, str(WEB / "tools" / "drive.mjs"), url, "--chromium", chromium],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._log,
            text=True,
            cwd=WEB,
        )
        self._answer()

    def _answer(self) -> Any:
        assert self._proc.stdout is not None
        line = self._proc.stdout.readline()
        if not line:
            raise BrowserError(f"the browser driver exited ({self._proc.poll()}); see {self._log.name}")
        answer = json.loads(line)
        if "error" in answer:
            raise BrowserError(answer["error"])
        return answer["ok"]

    def _request(self, request: dict[str, Any]) -> Any:
        assert self._proc.stdin is not None
        self._proc.stdin.write(json.dumps(request) + "\n")
        self._proc.stdin.flush()
        return self._answer()

    def eval(self, expression: str) -> Any:
        """The (awaited) value of a JavaScript expression in the page."""
        return self._request({"eval": expression})

    def screenshot(self, path: Path) -> None:
        self._request({"screenshot": str(path)})

    def profile(self, seconds: float) -> list[list[Any]]:
        """The page's main thread over ``seconds``: ``[self ms, function, file:line]``, top 25."""
        result: list[list[Any]] = self._request({"profile_ms": int(seconds * 1000)})
        return result

    def close(self) -> None:
        if self._proc.poll() is None:
            try:
                assert self._proc.stdin is not None
                self._proc.stdin.write(json.dumps({"close": True}) + "\n")
                self._proc.stdin.flush()
                self._proc.wait(timeout=20)
            except (OSError, subprocess.TimeoutExpired):
                self._proc.kill()
                self._proc.wait(timeout=10)
        for pipe in (self._proc.stdin, self._proc.stdout):
            if pipe is not None:
                pipe.close()
        self._log.close()

    def __enter__(self) -> BrowserPage:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
