"""The one process harness (launch.processes): start, wait, stop, logs."""

from __future__ import annotations

import sys

import pytest

from launch.processes import ProcessGroup
from tests.helpers.waiting import free_port


def test_a_process_is_waited_for_its_port_and_stopped_with_sigterm(tmp_path):
    port = free_port()
    server = (
        "import socket, signal, sys, time\n"
        "signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))\n"
        f"s = socket.socket(); s.bind(('127.0.0.1', {port})); s.listen()\n"
        "print('listening', flush=True)\n"
        "time.sleep(60)\n"
    )
    with ProcessGroup(tmp_path) as group:
        proc = group.start("server", [sys.executable, "-c", server])
        group.wait_port(proc, port, timeout=30)
        assert "listening" in group.log("server")
        assert group.stop(proc) == 0
    assert proc.returncode == 0


def test_a_process_that_exits_early_fails_the_wait_with_its_log(tmp_path):
    with ProcessGroup(tmp_path) as group:
        proc = group.start(
            "broken", [sys.executable, "-c", "print('cannot start: no key'); raise SystemExit(2)"]
        )
        expected = r"(?s)broken exited with 2 before ready.*cannot start: no key"
        with pytest.raises(RuntimeError, match=expected):
            group.wait_until(proc, lambda: False, what="ready", timeout=30)


def test_a_process_that_ignores_sigterm_is_killed_and_stop_all_reports_every_code(tmp_path):
    stubborn = (
        "import signal, time\n"
        "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
        "print('up', flush=True)\n"
        "time.sleep(60)\n"
    )
    group = ProcessGroup(tmp_path, env={"FACECODEC_X": "1"}, drop_env_prefix="FACECODEC_")
    proc = group.start("stubborn", [sys.executable, "-c", stubborn])
    quick = group.start("quick", [sys.executable, "-c", "import os; print(os.environ['FACECODEC_X'])"])
    group.wait_until(proc, lambda: "up" in group.log("stubborn"), what="up", timeout=30)
    quick.wait(timeout=30)
    assert group.log("quick").strip() == "1"  # the group's own variables pass, inherited ones not
    codes = group.stop_all(timeout=0.5)
    assert codes == {"quick": 0, "stubborn": -9}
    with pytest.raises(RuntimeError, match="not ready within 0.2 s"):
        group.wait_until(
            group.start("sleeper", [sys.executable, "-c", "import time; time.sleep(5)"]),
            lambda: False,
            what="ready",
            timeout=0.2,
        )
    group.stop_all(timeout=0.5)
