"""facecodec-meeting: start, watch and stop a whole meeting deployment described in one TOML file.

    facecodec-meeting up deploy/meeting/meeting.toml       # foreground; Ctrl-C stops everything
    facecodec-meeting status deploy/meeting/meeting.toml   # each process's state
    facecodec-meeting down deploy/meeting/meeting.toml     # stops a running `up`, in order

``up`` writes the run folder's CA, per-device certificates and zenoh configs (0600), starts the
router and the service (each waited for until ready), then the decoders and the encoders, each as
soon as its API key file exists. It restarts a process that exits by the file's ``[restart]``
policy, rotates the logs by ``[logs]``, and on Ctrl-C, SIGTERM or ``down`` stops the encoders,
the decoders, nginx, the service and the router, in that order. The file's keys are described in
``docs/deploy.md`` and in ``deploy/meeting/meeting.toml``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

from launch.deployment import load_deployment, missing_key_files, prepare, process_specs
from launch.supervisor import Supervisor, status_table
from transport.options import add_version_argument, plain

#: How often ``up`` looks at its processes.
POLL_S = 0.5


def _up(config: Path, *, admin_key_file: Path | None) -> int:
    deployment = load_deployment(config)
    running = _read_state(deployment.run_dir)
    if running and _alive(running.get("supervisor_pid")):
        print(
            f"facecodec-meeting: {config} is already up (supervisor pid {running['supervisor_pid']}); "
            f"`facecodec-meeting down {config}` first",
            file=sys.stderr,
        )
        return 1
    admin_key = admin_key_file.read_text().strip() if admin_key_file else None
    files = prepare(deployment, admin_key=admin_key)
    specs = process_specs(deployment, files, bin_dir=Path(sys.executable).parent)
    supervisor = Supervisor(
        specs,
        restart=deployment.restart,
        run_dir=deployment.run_dir,
        log_max_bytes=deployment.log_max_bytes,
        log_backups=deployment.log_backups,
        cwd=config.resolve().parent,
    )
    stop = False

    def on_signal(*_: Any) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        for line in supervisor.start_group("infrastructure"):
            print(line, flush=True)
        print(
            f"router {files.router_endpoint} (mutual TLS, CA {deployment.run_dir / 'certs' / 'ca.pem'}), "
            f"service {files.service_url} (admin key in {files.admin_key})",
            flush=True,
        )
        for problem in missing_key_files(deployment):
            print(problem, flush=True)
        while not stop:
            for line in supervisor.poll():
                print(line, flush=True)
            time.sleep(POLL_S)
    except RuntimeError as exc:  # the router or the service did not come up
        print(f"facecodec-meeting: {exc}", file=sys.stderr)
        supervisor.stop()
        return 1
    print("stopping: encoders, decoders, nginx, service, router", flush=True)
    codes = supervisor.stop()
    print(f"stopped; exit codes {codes}", flush=True)
    return 0


def _read_state(run_dir: Path) -> dict[str, Any] | None:
    path = run_dir / "state.json"
    try:
        state: dict[str, Any] = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: unreadable ({exc})") from None
    return state


def _alive(pid: object) -> bool:
    """Whether process ``pid`` runs (a zombie, exited but not yet reaped by its parent, does not)."""
    if not isinstance(pid, int):
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return True
    return fields[0] != "Z"


def _status(config: Path) -> int:
    deployment = load_deployment(config)
    state = _read_state(deployment.run_dir)
    if state is None:
        print(f"{config}: never started (no {deployment.run_dir / 'state.json'})")
        return 3
    up = _alive(state.get("supervisor_pid"))
    print(f"{config}: " + (f"up (supervisor pid {state['supervisor_pid']})" if up else "down"))
    print(status_table(state))
    return 0 if up else 3


def _down(config: Path, *, timeout: float) -> int:
    deployment = load_deployment(config)
    state = _read_state(deployment.run_dir)
    pid = state.get("supervisor_pid") if state else None
    if not _alive(pid):
        print(f"{config}: not up")
        return 0
    assert isinstance(pid, int)
    os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.2)
    if _alive(pid):
        print(
            f"facecodec-meeting: the supervisor (pid {pid}) did not stop within {timeout:g} s",
            file=sys.stderr,
        )
        return 1
    final = _read_state(deployment.run_dir)
    print(status_table(final) if final else f"{config}: down")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="facecodec-meeting", description=plain(__doc__.splitlines()[0]))
    add_version_argument(parser)
    commands = parser.add_subparsers(dest="command", required=True, metavar="{up,status,down}")
    up = commands.add_parser("up", help="start the deployment and watch it (foreground; Ctrl-C stops it)")
    up.add_argument("config", type=Path, help="the deployment's TOML file")
    up.add_argument(
        "--admin-key-file",
        type=Path,
        help="the service's admin key (default: a new one, written to RUN_DIR/admin.key, 0600)",
    )
    status = commands.add_parser("status", help="each process's state (exit status 3 when not up)")
    status.add_argument("config", type=Path, help="the deployment's TOML file")
    down = commands.add_parser("down", help="stop a running `up`: encoders, decoders, service, router")
    down.add_argument("config", type=Path, help="the deployment's TOML file")
    down.add_argument("--timeout", type=float, default=90.0, help="seconds to wait for it (default 90)")
    args = parser.parse_args(argv)
    try:
        if args.command == "up":
            return _up(args.config, admin_key_file=args.admin_key_file)
        if args.command == "status":
            return _status(args.config)
        return _down(args.config, timeout=args.timeout)
    except (ValueError, OSError) as exc:
        print(f"facecodec-meeting: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
