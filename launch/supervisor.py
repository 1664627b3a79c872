"""Runs a deployment's processes: starts them in order, restarts a crashed one by its
:class:`~launch.deployment.RestartPolicy`, rotates their logs, writes their state, stops them in
reverse order.

Each process is in one of these states, written to ``state.json`` in the run folder at every
change (``facecodec-meeting status`` reads it):

``waiting``
    a member whose key file does not exist yet; it starts when the file appears.
``running``
    started (and, for the router and the service, ready).
``restarting``
    exited; started again after the policy's delay.
``exited``
    exited with status 0 and the policy does not restart it (an encoder's ``--duration``).
``failed``
    exited and not restarted: the policy says so, or it restarted too often.
``stopped``
    stopped by the supervisor.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from subprocess import Popen
from typing import Any

from launch.deployment import Deployment, PreparedFiles, ProcessSpec, RestartPolicy, process_specs
from launch.processes import ProcessGroup, rotate_log

__all__ = ["Supervisor", "running_deployment"]


@dataclass
class _Process:
    spec: ProcessSpec
    state: str = "waiting"
    proc: Popen[bytes] | None = None
    exit_code: int | None = None
    restarts: list[float] = field(default_factory=list)
    restart_at: float | None = None
    since: float = field(default_factory=time.time)


class Supervisor:
    """The processes of ``specs`` (in start order), logs and ``state.json`` in ``run_dir``.

    Parameters
    ----------
    specs
        What to run, router and service first (:func:`launch.deployment.process_specs`).
    restart
        When an exited process is started again.
    run_dir
        ``logs/<name>.log`` and ``state.json`` go there.
    log_max_bytes, log_backups
        Each log is rotated past ``log_max_bytes``, ``log_backups`` old ones kept.
    cwd
        The processes' working directory (the deployment file's folder: relative paths in
        their options are relative to it).
    clock
        Seconds, monotonic (injected in tests).
    """

    def __init__(
        self,
        specs: Sequence[ProcessSpec],
        *,
        restart: RestartPolicy,
        run_dir: Path,
        log_max_bytes: int = 10_000_000,
        log_backups: int = 3,
        cwd: Path | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.processes = {spec.name: _Process(spec) for spec in specs}
        self.restart = restart
        self.run_dir = Path(run_dir)
        self.state_file = self.run_dir / "state.json"
        self.group = ProcessGroup(self.run_dir / "logs", drop_env_prefix="FACECODEC_", cwd=cwd)
        self.log_max_bytes, self.log_backups = log_max_bytes, log_backups
        self.clock = clock
        self.order: list[str] = []  # names in the order they were first started
        self.write_state()

    # -- starting --------------------------------------------------------------------------------
    def start_group(self, group: str) -> list[str]:
        """Start every process of ``group`` whose prerequisites hold (the router and the service
        are waited for until ready); events as lines."""
        events = []
        for p in self.processes.values():
            if p.spec.group == group and p.state == "waiting":
                events += self._try_start(p)
        return events

    def _try_start(self, p: _Process) -> list[str]:
        if p.spec.needs_file is not None and not p.spec.needs_file.is_file():
            return []
        p.proc = self.group.start(p.spec.name, p.spec.args, env=p.spec.env)
        if p.spec.ready_port is not None:
            self.group.wait_port(p.proc, p.spec.ready_port, timeout=60)
        if p.spec.ready_url is not None:
            self.group.wait_http(p.proc, p.spec.ready_url, timeout=120)
        p.state, p.exit_code, p.restart_at, p.since = "running", None, None, time.time()
        if p.spec.name not in self.order:
            self.order.append(p.spec.name)
        self.write_state()
        return [f"{p.spec.name}: running (pid {p.proc.pid})"]

    # -- watching --------------------------------------------------------------------------------
    def poll(self) -> list[str]:
        """One round: note exits, restart by the policy when due, start members whose key file
        appeared, rotate logs. Events as lines."""
        now = self.clock()
        events: list[str] = []
        for p in self.processes.values():
            if p.state == "running" and p.proc is not None and p.proc.poll() is not None:
                events.append(self._exited(p, int(p.proc.returncode), now))
            elif p.state == "restarting" and p.restart_at is not None and now >= p.restart_at:
                p.restarts.append(now)
                try:
                    events += self._try_start(p)
                except RuntimeError as exc:  # not ready in time: counts as another crash
                    events.append(self._exited(p, -1, now, reason=str(exc).splitlines()[0]))
            elif p.state == "waiting" and p.spec.group == "members" and self._infrastructure_up():
                events += self._try_start(p)
            rotate_log(
                self.group.log_dir / f"{p.spec.name}.log",
                max_bytes=self.log_max_bytes,
                backups=self.log_backups,
            )
        return events

    def _infrastructure_up(self) -> bool:
        return all(p.state == "running" for p in self.processes.values() if p.spec.group == "infrastructure")

    def _exited(self, p: _Process, code: int, now: float, *, reason: str = "") -> str:
        p.exit_code, p.since = code, time.time()
        recent = [t for t in p.restarts if now - t <= self.restart.window_s]
        p.restarts = recent
        what = f"{p.spec.name}: exited with {code}" + (f" ({reason})" if reason else "")
        if not self.restart.wants_restart(code):
            p.state = "exited" if code == 0 else "failed"
            note = "" if code == 0 else f" (restart policy {self.restart.policy!r}: not restarted)"
        elif len(recent) >= self.restart.max_restarts:
            p.state = "failed"
            note = f"; {len(recent)} restarts within {self.restart.window_s:g} s: not restarted again"
        else:
            delay = self.restart.delay(len(recent))
            p.state, p.restart_at = "restarting", now + delay
            note = f"; restarting in {delay:g} s (restart {len(recent) + 1} of {self.restart.max_restarts})"
        self.write_state()
        return what + note

    # -- stopping --------------------------------------------------------------------------------
    def stop(self, timeout: float = 20.0) -> dict[str, int]:
        """Stop everything, the last started first (encoders, decoders, service, router); the
        exit codes by name."""
        codes = {}
        for name in reversed(self.order):
            p = self.processes[name]
            if p.proc is not None:
                codes[name] = self.group.stop(p.proc, timeout)
                if p.state in ("running", "restarting"):
                    p.state, p.exit_code, p.since = "stopped", codes[name], time.time()
        for p in self.processes.values():
            if p.state in ("waiting", "restarting"):
                p.state = "stopped"
        self.write_state(supervisor_running=False)
        return codes

    # -- state -----------------------------------------------------------------------------------
    def snapshot(self) -> dict[str, Any]:
        return {
            name: {
                "state": p.state,
                "pid": p.proc.pid if p.proc is not None else None,
                "exit_code": p.exit_code,
                "restarts": len(p.restarts),
                "since": round(p.since, 3),
                "log": str(self.group.log_dir / f"{name}.log"),
                **(
                    {"waiting_for": str(p.spec.needs_file)}
                    if p.state == "waiting" and p.spec.needs_file
                    else {}
                ),
            }
            for name, p in self.processes.items()
        }

    def write_state(self, *, supervisor_running: bool = True) -> None:
        """``state.json``, replaced whole (never half-written)."""
        state = {
            "supervisor_pid": os.getpid() if supervisor_running else None,
            "updated": round(time.time(), 3),
            "processes": self.snapshot(),
        }
        tmp = self.state_file.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(state, indent=2) + "\n")
        tmp.replace(self.state_file)


def status_table(state: dict[str, Any], *, now: float | None = None) -> str:
    """``state.json`` as a table: name, state, pid, restarts, for how long, log."""
    now = time.time() if now is None else now
    rows = [("NAME", "STATE", "PID", "RESTARTS", "SINCE", "LOG")]
    for name, p in state["processes"].items():
        state_text = p["state"] + (f" ({p['exit_code']})" if p["exit_code"] not in (None, 0) else "")
        if "waiting_for" in p:
            state_text += f" for {p['waiting_for']}"
        rows.append(
            (
                name,
                state_text,
                str(p["pid"] or "-"),
                str(p["restarts"]),
                f"{now - p['since']:.0f} s",
                p["log"],
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]) - 1)]
    return "\n".join(
        "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=False)) + "  " + r[-1] for r in rows
    )


@contextmanager
def running_deployment(
    deployment: Deployment, files: PreparedFiles, *, poll_s: float = 0.2
) -> Iterator[Supervisor]:
    """A prepared deployment's processes under a :class:`Supervisor` (the console scripts beside
    this interpreter), its infrastructure started, then polled on a thread of its own (restarts,
    members whose key file appears) until the block ends, when everything is stopped: what the
    browser tests and ``make bench-browser`` run their meetings in."""
    supervisor = Supervisor(
        process_specs(deployment, files, bin_dir=Path(sys.executable).parent),
        restart=deployment.restart,
        run_dir=deployment.run_dir,
        cwd=deployment.run_dir,
    )
    stop = threading.Event()

    def watch() -> None:
        while not stop.is_set():
            supervisor.poll()
            stop.wait(poll_s)

    try:
        supervisor.start_group("infrastructure")
        threading.Thread(target=watch, name="supervisor", daemon=True).start()
        yield supervisor
    finally:
        stop.set()
        supervisor.stop()
