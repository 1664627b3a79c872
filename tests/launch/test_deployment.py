"""A meeting deployment in one TOML file (launch.deployment), its supervisor (launch.supervisor)
and the command that runs it (facecodec-meeting)."""

from __future__ import annotations

import json
import os
import re
import signal
import ssl
import stat
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.x509.oid import NameOID

from launch.deployment import ProcessSpec, RestartPolicy, load_deployment, prepare, process_specs
from launch.processes import executable, find_nginx, rotate_log
from launch.supervisor import Supervisor
from tests.helpers.processes import meeting_up

MINIMAL = '[meeting]\ntenant = "acme"\nroom = "standup"\n'


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "meeting.toml"
    path.write_text(text)
    return path


def test_the_shipped_example_parses_with_its_documented_defaults():
    example = Path(__file__).resolve().parents[2] / "deploy" / "meeting" / "meeting.toml"
    d = load_deployment(example)
    assert (d.tenant, d.room, d.router_kind, d.router_port, d.service_port) == (
        "demo",
        "demo-room",
        "python",
        7447,
        8750,
    )
    assert d.restart == RestartPolicy("on-failure", 3, 60.0, 1.0)
    assert d.run_dir == example.parent / "run"
    assert [e.speaker for e in d.encoders] == ["demo-a"] and [x.name for x in d.decoders] == ["viewer"]
    assert d.encoders[0].key_file == example.parent / "keys" / "demo-a.key"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[meeting]\nroom = "r"\n', r"\[meeting\] tenant is missing"),
        (MINIMAL + "[router]\nprot = 7447\n", r"\[router\] unknown key\(s\): prot"),
        (MINIMAL + '[router]\nport = "7447"\n', r"\[router\] port must be a int, got '7447'"),
        (MINIMAL + "[router]\nport = 70000\n", r"\[router\] port must be a port"),
        (MINIMAL + '[restart]\npolicy = "sometimes"\n', r"\[restart\] policy must be one of never"),
        (MINIMAL + '[router]\nkind = "mosquitto"\n', r"\[router\] kind must be python or zenohd"),
        (
            MINIMAL
            + '[[encoder]]\nspeaker = "a"\nkey_file = "k"\n[[encoder]]\nspeaker = "a"\nkey_file = "k"\n',
            r"a speaker appears twice",
        ),
        (MINIMAL + '[[decoder]]\nname = "v"\n', r"\[\[decoder\]\] #1 key_file is missing"),
        (MINIMAL + "[meeting\n", r"not valid TOML"),
        ('[meeting]\ntenant = "a/b"\nroom = "r"\n', r"tenant"),
    ],
)
def test_a_bad_deployment_file_is_refused_naming_the_file_and_the_key(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(ValueError, match=message) as err:
        load_deployment(path)
    assert str(path) in str(err.value)


def test_prepare_writes_per_device_certificates_named_as_the_acl_expects_and_secrets_0600(tmp_path):
    path = write(
        tmp_path,
        MINIMAL
        + "[router]\nport = 0\n[service]\nport = 0\nhttps = false\n"
        + '[[decoder]]\nname = "wall"\nkey_file = "t.key"\n'
        + '[[encoder]]\nspeaker = "ann"\nkey_file = "ann.key"\n',
    )
    d = load_deployment(path)
    files = prepare(d)
    assert files.router_port > 0 and files.service_port > 0
    run = tmp_path / "run"
    secrets_written = [files.admin_key, *files.client_configs.values(), *(run / "certs").glob("*.key")]
    assert len(secrets_written) == 1 + 3 + 5  # admin key, 3 client configs, CA + router + 3 device keys
    for secret in secrets_written:
        assert stat.S_IMODE(secret.stat().st_mode) == 0o600, secret
    common_names = {}
    for device in ("service", "decoder-wall", "encoder-ann"):
        cert = x509.load_pem_x509_certificate((run / "certs" / f"{device}.pem").read_bytes())
        common_names[device] = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
        tls = json.loads(files.client_configs[device].read_text())["transport"]["link"]["tls"]
        assert tls["enable_mtls"] is True and tls["connect_certificate"].endswith(f"{device}.pem")
    assert common_names == {
        "service": "service",
        "decoder-wall": "decoder.acme",
        "encoder-ann": "encoder.acme.ann",
    }
    router = json.loads(files.router_config.read_text())
    assert router["listen"]["endpoints"] == [f"tls/127.0.0.1:{files.router_port}"]
    assert router["transport"]["link"]["tls"]["enable_mtls"] is True
    # Per-speaker encoder credentials only: no shared encoder.acme subject.
    subjects = {s["id"]: s for s in router["access_control"]["subjects"]}
    assert not any("encoder.acme" in s.get("cert_common_names", []) for s in subjects.values())
    specs = process_specs(d, files, bin_dir=Path(sys.executable).parent)
    assert [s.name for s in specs] == ["router", "service", "decoder-wall", "encoder-ann"]
    assert specs[3].needs_file == tmp_path / "ann.key"
    assert "--speaker" in specs[3].args and "ann" in specs[3].args


def test_restart_policy_delays_double_and_on_failure_leaves_a_clean_exit_alone():
    policy = RestartPolicy("on-failure", max_restarts=3, window_s=60, backoff_s=1)
    assert [policy.delay(n) for n in range(7)] == [1, 2, 4, 8, 16, 30, 30]
    assert policy.wants_restart(1) and policy.wants_restart(-9) and not policy.wants_restart(0)
    assert RestartPolicy("always").wants_restart(0) and not RestartPolicy("never").wants_restart(1)


class FakeClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def wait_exit(supervisor: Supervisor, name: str) -> None:
    proc = supervisor.processes[name].proc
    assert proc is not None
    proc.wait(timeout=30)


def test_a_crashing_process_is_restarted_with_backoff_then_left_failed(tmp_path):
    clock = FakeClock()
    crash = ProcessSpec(
        "crasher", (sys.executable, "-c", "print('starting'); raise SystemExit(3)"), "infrastructure"
    )
    supervisor = Supervisor(
        [crash], restart=RestartPolicy("on-failure", 2, 60, 1), run_dir=tmp_path, clock=clock
    )
    supervisor.start_group("infrastructure")
    events = []
    for expected_delay in (1, 2):
        wait_exit(supervisor, "crasher")
        events += supervisor.poll()
        assert supervisor.processes["crasher"].state == "restarting"
        clock.now += expected_delay - 0.01
        events += supervisor.poll()
        assert supervisor.processes["crasher"].state == "restarting"  # not before its delay
        clock.now += 0.02
        events += supervisor.poll()
        assert supervisor.processes["crasher"].state == "running"
    wait_exit(supervisor, "crasher")
    events += supervisor.poll()
    state = json.loads((tmp_path / "state.json").read_text())["processes"]["crasher"]
    assert state["state"] == "failed" and state["exit_code"] == 3 and state["restarts"] == 2
    assert "restarting in 1 s (restart 1 of 2)" in events[0]
    assert "2 restarts within 60 s: not restarted again" in events[-1]
    assert (tmp_path / "logs" / "crasher.log").read_text().count("starting") == 3
    supervisor.stop()


def test_members_wait_for_their_key_file_and_everything_stops_last_started_first(tmp_path):
    order_file = tmp_path / "order.txt"

    def sleeper(name: str) -> tuple[str, ...]:
        code = (
            "import signal, sys, time\n"
            "def stop(*_):\n"
            f"    open({str(order_file)!r}, 'a').write({name!r} + '\\n'); sys.exit(0)\n"
            "signal.signal(signal.SIGTERM, stop)\n"
            "time.sleep(60)\n"
        )
        return (sys.executable, "-c", code)

    key = tmp_path / "viewer.key"
    specs = [
        ProcessSpec("router", sleeper("router"), "infrastructure"),
        ProcessSpec("service", sleeper("service"), "infrastructure"),
        ProcessSpec("decoder-viewer", sleeper("decoder-viewer"), "members", needs_file=key),
    ]
    supervisor = Supervisor(specs, restart=RestartPolicy("never"), run_dir=tmp_path)
    supervisor.start_group("infrastructure")
    supervisor.poll()
    assert supervisor.processes["decoder-viewer"].state == "waiting"
    state = json.loads((tmp_path / "state.json").read_text())["processes"]["decoder-viewer"]
    assert state["waiting_for"] == str(key)
    key.write_text("k")
    assert supervisor.poll() == [
        f"decoder-viewer: running (pid {supervisor.processes['decoder-viewer'].proc.pid})"
    ]
    time.sleep(0.5)  # let each install its SIGTERM handler
    codes = supervisor.stop()
    assert codes == {"decoder-viewer": 0, "service": 0, "router": 0}
    assert order_file.read_text().split() == ["decoder-viewer", "service", "router"]
    assert {p["state"] for p in json.loads((tmp_path / "state.json").read_text())["processes"].values()} == {
        "stopped"
    }


def test_a_log_past_its_bound_is_rotated_and_old_ones_dropped(tmp_path):
    log = tmp_path / "x.log"
    with open(log, "ab") as writer:  # the child's descriptor, kept open across rotations
        for round_ in range(5):
            writer.write(bytes([65 + round_]) * 5000)
            writer.flush()
            assert rotate_log(log, max_bytes=4096, backups=2)
        writer.write(b"after")
        writer.flush()
    assert log.read_bytes() == b"after"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.log", "x.log.1", "x.log.2"]
    assert Path(f"{log}.1").read_bytes() == b"E" * 5000 and Path(f"{log}.2").read_bytes() == b"D" * 5000
    assert not rotate_log(log, max_bytes=4096, backups=2)


def _meeting(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [executable("facecodec-meeting"), *args], capture_output=True, text=True, timeout=timeout
    )


def test_facecodec_meeting_starts_restarts_a_killed_service_and_stops_in_order(tmp_path):
    """The real command on a real router, service and nginx: ``up`` in the background,
    ``status``, HTTPS with the deployment's CA, the service killed with SIGKILL and restarted by
    the policy, ``down``."""
    if find_nginx() is None:
        pytest.skip("nginx is not installed (deploy/install-test-deps.sh installs it)")
    config = write(
        tmp_path,
        MINIMAL
        + "[restart]\nbackoff_s = 0.2\n[router]\nport = 0\n[service]\nport = 0\nhttps_port = 0\n"
        + '[[decoder]]\nname = "wall"\nkey_file = "never-written.key"\n',
    )
    up, state = meeting_up(config, timeout=120)
    state_file = tmp_path / "run" / "state.json"
    try:
        status = _meeting("status", str(config))
        assert status.returncode == 0, status.stdout + status.stderr
        assert "up (supervisor pid" in status.stdout
        assert "waiting for" in status.stdout and "never-written.key" in status.stdout
        # The members' way in: HTTPS through nginx with a certificate of the deployment's CA.
        run = tmp_path / "run"
        https_port = re.search(r"listen 127\.0\.0\.1:(\d+) ssl", (run / "nginx" / "nginx.conf").read_text())
        assert https_port is not None
        trust = ssl.create_default_context(cafile=str(run / "certs" / "ca.pem"))
        with urllib.request.urlopen(
            f"https://localhost:{https_port[1]}/healthz", timeout=10, context=trust
        ) as r:
            assert r.status == 200
        with pytest.raises(urllib.error.URLError, match="CERTIFICATE_VERIFY_FAILED"):
            urllib.request.urlopen(f"https://localhost:{https_port[1]}/healthz", timeout=10)
        service_pid = state["processes"]["service"]["pid"]
        os.kill(service_pid, signal.SIGKILL)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            service = json.loads(state_file.read_text())["processes"]["service"]
            if service["restarts"] == 1 and service["state"] == "running":
                break
            time.sleep(0.3)
        assert service["restarts"] == 1 and service["pid"] != service_pid, service
        down = _meeting("down", str(config), timeout=120)
        assert down.returncode == 0, down.stdout + down.stderr
    finally:
        if up.poll() is None:
            up.send_signal(signal.SIGTERM)
        out = up.communicate(timeout=60)[0]
    assert up.returncode == 0, out
    assert "service: exited with -9; restarting in 0.2 s (restart 1 of 3)" in out
    assert "stopping: encoders, decoders, nginx, service, router" in out
    final = json.loads(state_file.read_text())
    assert final["supervisor_pid"] is None
    assert {p["state"] for p in final["processes"].values()} == {"stopped"}
    for p in final["processes"].values():
        if p["pid"]:
            with pytest.raises(ProcessLookupError):
                os.kill(p["pid"], 0)
    assert _meeting("status", str(config)).returncode == 3
    # The service (a zenoh client of the router: it does not start without its mTLS session)
    # logged its requests, and no longer answers.
    service_log = (tmp_path / "run" / "logs" / "service.log").read_text()
    assert "GET /healthz 200" in service_log
    port = re.search(r"Uvicorn running on http://127\.0\.0\.1:(\d+)", service_log)
    assert port is not None
    with pytest.raises(OSError):
        urllib.request.urlopen(f"http://127.0.0.1:{port.group(1)}/healthz", timeout=2)
