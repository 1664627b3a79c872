"""One process harness for everything that starts facecodec processes together: ``make demo``
(:mod:`launch.demo`), the benchmarks and the tests.

A :class:`ProcessGroup` starts processes with a log file each (stdout and stderr), waits until one
is ready (a port that accepts connections, an HTTP URL that answers 200, or any predicate), failing
with the tail of its log when it exits or the wait times out, and stops them: SIGTERM, then
SIGKILL after a timeout, last started first. Every wait is bounded.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

from transport.process_limits import raise_open_files_limit

__all__ = ["NGINX_TEMPLATE", "ProcessGroup", "executable", "find_nginx", "nginx_config", "rotate_log"]

#: The reverse-proxy configuration of ``deploy/nginx/`` (in a source checkout).
NGINX_TEMPLATE = Path(__file__).resolve().parents[1] / "deploy" / "nginx" / "facecodec-service.conf"


def executable(name: str) -> str:
    """A console script of this installation (``facecodec-router``, ...), beside the interpreter."""
    return str(Path(sys.executable).parent / name)


def find_nginx() -> str | None:
    """Debian's nginx (``deploy/install-test-deps.sh`` installs it), or ``None``."""
    import shutil

    return shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)


def nginx_config(
    run_dir: Path,
    *,
    listen: int,
    service: int | Sequence[int],
    certificate: Path,
    private_key: Path,
    address: str = "127.0.0.1",
    template: Path = NGINX_TEMPLATE,
    bridges: Mapping[str, int] | None = None,
) -> Path:
    """``deploy/nginx/facecodec-service.conf`` as a complete nginx.conf in ``run_dir``: its
    ``@...@`` placeholders filled in (TLS on ``address:listen`` with ``certificate`` and
    ``private_key``, the service on 127.0.0.1:``service``, one port or each instance's, each
    tenant of ``bridges`` to its zenoh bridge's WebSocket on 127.0.0.1:port; as root, workers
    run as root so that they can use a private temporary folder), for tests and benchmarks."""
    text = template.read_text()
    for key, value in (
        ("@RUN_DIR@", str(run_dir)),
        ("@LISTEN_ADDRESS@", address),
        ("@LISTEN_PORT@", str(listen)),
        (
            "@SERVICE_SERVERS@",
            "\n".join(
                f"        server 127.0.0.1:{port} max_fails=1 fail_timeout=5s;"
                for port in ([service] if isinstance(service, int) else service)
            ),
        ),
        ("@TLS_CERTIFICATE@", str(certificate)),
        ("@TLS_PRIVATE_KEY@", str(private_key)),
        (
            "@ZENOH_BRIDGES@",
            "\n".join(f"        ~^/zenoh/{t}/ 127.0.0.1:{p};" for t, p in sorted((bridges or {}).items())),
        ),
    ):
        text = text.replace(key, value)
    left = sorted(set(re.findall(r"@[A-Z_]+@", text)))
    if left:
        raise ValueError(f"{template}: placeholders left unfilled: {', '.join(left)}")
    if os.geteuid() == 0:
        text = "user root root;\n" + text
    path = Path(run_dir) / "nginx.conf"
    path.write_text(text)
    return path


def build_processes_under(folder: Path) -> list[int]:
    """The pids of the model build processes (``python -m service.build_worker``) working in
    ``folder`` (a build worker's data directory), read from ``/proc``."""
    where = str(folder) + "/"
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().decode("utf-8", "replace").split("\0")
        except OSError:  # it ended meanwhile
            continue
        if "service.build_worker" in argv and any(arg.startswith(where) for arg in argv):
            pids.append(int(entry.name))
    return pids


def rotate_log(path: Path, *, max_bytes: int, backups: int) -> bool:
    """When ``path`` is larger than ``max_bytes``: ``path.N`` becomes ``path.N+1`` (the oldest
    beyond ``backups`` is removed), a copy of ``path`` becomes ``path.1`` and ``path`` is
    truncated in place (its writer keeps its descriptor; it appends, so it writes on at the new
    end). What a process writes between the copy and the truncation is lost. Whether it rotated."""
    try:
        if path.stat().st_size <= max_bytes:
            return False
    except FileNotFoundError:
        return False
    import shutil

    Path(f"{path}.{backups}").unlink(missing_ok=True)
    for n in range(backups - 1, 0, -1):
        older = Path(f"{path}.{n}")
        if older.exists():
            older.rename(f"{path}.{n + 1}")
    shutil.copyfile(path, f"{path}.1")
    with open(path, "r+b") as f:
        f.truncate(0)
    return True


class ProcessGroup:
    """Processes started together and stopped together.

    Parameters
    ----------
    log_dir
        Where ``<name>.log`` of each process goes.
    env
        Variables added to (or replacing) the environment of every process.
    drop_env_prefix
        Variables starting with it are not inherited (the service reads ``FACECODEC_*``).
    cwd
        Working directory of the processes.
    """

    def __init__(
        self,
        log_dir: Path,
        *,
        env: Mapping[str, str] | None = None,
        drop_env_prefix: str | None = None,
        cwd: Path | None = None,
    ) -> None:
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        # Routers and the service hold many connections; the children inherit this limit.
        raise_open_files_limit()
        base = {
            k: v for k, v in os.environ.items() if not (drop_env_prefix and k.startswith(drop_env_prefix))
        }
        self.env = {**base, **(env or {})}
        self.cwd = cwd
        self.started: list[tuple[str, subprocess.Popen[bytes]]] = []

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop_all()

    # -- starting ----------------------------------------------------------------------------------
    def start(
        self, name: str, args: Sequence[str], *, env: Mapping[str, str] | None = None
    ) -> subprocess.Popen[bytes]:
        """Start ``args`` with its output appended to ``<log_dir>/<name>.log``."""
        with open(self.log_dir / f"{name}.log", "ab") as log:
            proc = subprocess.Popen(
                list(args),
                stdout=log,
                stderr=subprocess.STDOUT,
                env={**self.env, **(env or {})},
                cwd=self.cwd,
            )
        self.started.append((name, proc))
        return proc

    def start_module(
        self, name: str, module: str, *args: str, env: Mapping[str, str] | None = None
    ) -> subprocess.Popen[bytes]:
        """``python -m module args`` with this interpreter."""
        return self.start(name, [sys.executable, "-m", module, *args], env=env)

    def start_nginx(
        self,
        name: str,
        *,
        listen: int,
        service: int,
        certificate: Path,
        private_key: Path,
        bridges: Mapping[str, int] | None = None,
    ) -> subprocess.Popen[bytes]:
        """``deploy/nginx/`` in front of the service on 127.0.0.1:``service``, TLS on
        127.0.0.1:``listen`` (:func:`nginx_config`, its files in ``<log_dir>/<name>/``), once the
        port accepts. ``FileNotFoundError`` when nginx is not installed."""
        nginx = find_nginx()
        if nginx is None:
            raise FileNotFoundError("nginx is not installed (deploy/install-test-deps.sh installs it)")
        run_dir = self.log_dir / name
        run_dir.mkdir(exist_ok=True)
        conf = nginx_config(
            run_dir,
            listen=listen,
            service=service,
            certificate=certificate,
            private_key=private_key,
            bridges=bridges,
        )
        proc = self.start(name, [nginx, "-c", str(conf), "-g", "daemon off;"])
        self.wait_port(proc, listen, timeout=30)
        return proc

    def start_router(
        self, name: str, config: Mapping[str, Any], *, port: int, kind: str = "python"
    ) -> subprocess.Popen[bytes]:
        """A zenoh router of ``kind`` (``python``: ``facecodec-router``; ``zenohd``) with this
        config (written to ``<log_dir>/<name>.json5``, read with ``-c``), once ``port`` accepts."""
        from transport.zenohd import router_command

        path = self.log_dir / f"{name}.json5"
        path.write_text(json.dumps(config, indent=2) + "\n")
        proc = self.start(name, router_command(kind, path), env={"RUST_LOG": "warn"})
        self.wait_port(proc, port)
        return proc

    def start_bridge(
        self, name: str, *, tenant: str, connect: str, password: str, ws_port: int
    ) -> subprocess.Popen[bytes]:
        """``tenant``'s zenoh bridge for meeting pages (:mod:`transport.bridge`): a client of the
        router at ``connect`` as ``decoder-<tenant>``, its WebSocket on 127.0.0.1:``ws_port``,
        once that port accepts."""
        from transport.bridge import bridge_command, bridge_config

        path = self.log_dir / f"{name}.json5"
        config = bridge_config(tenant=tenant, connect=connect, password=password)
        path.write_text(json.dumps(config, indent=2))
        proc = self.start(name, bridge_command(path, ws_port=ws_port), env={"RUST_LOG": "warn"})
        self.wait_port(proc, ws_port)
        return proc

    def log(self, name: str) -> str:
        """What the process ``name`` wrote so far."""
        path = self.log_dir / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    # -- waiting -----------------------------------------------------------------------------------
    def wait_until(
        self,
        proc: subprocess.Popen[bytes],
        ready: Callable[[], bool],
        *,
        what: str,
        timeout: float = 60.0,
        interval: float = 0.1,
    ) -> None:
        """Poll ``ready()`` until true; ``RuntimeError`` (with the log's tail) when ``proc`` exits
        first or ``timeout`` passes."""
        name = self._name(proc)
        deadline = time.monotonic() + timeout
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"{name} exited with {proc.returncode} before {what}:\n{self._tail(name)}")
            if ready():
                return
            if time.monotonic() > deadline:
                raise RuntimeError(f"{name}: not {what} within {timeout:g} s:\n{self._tail(name)}")
            time.sleep(interval)

    def wait_port(self, proc: subprocess.Popen[bytes], port: int, *, timeout: float = 60.0) -> None:
        """Until 127.0.0.1:``port`` accepts a connection."""

        def accepts() -> bool:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=1):
                    return True
            except OSError:
                return False

        self.wait_until(proc, accepts, what=f"listening on port {port}", timeout=timeout)

    def wait_http(self, proc: subprocess.Popen[bytes], url: str, *, timeout: float = 60.0) -> None:
        """Until ``url`` answers 200."""

        def answers() -> bool:
            try:
                with urllib.request.urlopen(url, timeout=2) as r:
                    return bool(r.status == 200)
            except OSError:
                return False

        self.wait_until(proc, answers, what=f"answering {url}", timeout=timeout, interval=0.2)

    # -- stopping ----------------------------------------------------------------------------------
    @staticmethod
    def stop(proc: subprocess.Popen[bytes], timeout: float = 20.0) -> int:
        """SIGTERM, then SIGKILL after ``timeout``; the exit code."""
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
        return int(proc.returncode)

    def stop_all(self, timeout: float = 20.0) -> dict[str, int]:
        """Stop every process, last started first; their exit codes by name."""
        return {name: self.stop(proc, timeout) for name, proc in reversed(self.started)}

    def _name(self, proc: subprocess.Popen[bytes]) -> str:
        return next((name for name, p in self.started if p is proc), f"process {proc.pid}")

    def _tail(self, name: str, chars: int = 2000) -> str:
        return self.log(name)[-chars:]
