"""A whole meeting deployment described in one TOML file, and the processes it runs.

TOML, read with the standard library's :mod:`tomllib`: no dependency, comments for the operator,
and one obvious type per value. zenoh's own JSON5 files are generated from it
(``transport/access.py``), never written by hand. An example with every key is
``deploy/meeting/meeting.toml``; ``docs/deploy.md`` describes it. Relative paths are relative to
the file's folder.

:func:`load_deployment` parses and checks the file (every problem is a ``ValueError`` naming
the key); :func:`prepare` writes the run folder's secrets: a CA of the deployment and one key pair
and certificate per device (mutual TLS to the router, the common name is the device's ACL
subject), the router's config, one zenoh client config per device, the service's admin key,
every secret 0600; :func:`process_specs` gives the command lines, in start order.
"""

from __future__ import annotations

import json
import secrets
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from launch.certificates import CertificateAuthority, write_private
from proto.keys import check_name
from transport.access import router_config, subject_names

__all__ = [
    "Deployment",
    "EncoderSpec",
    "DecoderSpec",
    "PreparedFiles",
    "ProcessSpec",
    "RestartPolicy",
    "load_deployment",
    "parse_deployment",
    "prepare",
    "process_specs",
]

RESTART_POLICIES = ("never", "on-failure", "always")


@dataclass(frozen=True)
class RestartPolicy:
    """When a process that exits is started again: ``never``; ``on-failure`` (a non-zero exit
    or a signal); ``always``. At most ``max_restarts`` within ``window_s`` seconds, the n-th
    restart after ``backoff_s * 2**(n-1)`` seconds (at most 30 s); beyond that the process stays
    ``failed`` and the others keep running."""

    policy: str = "on-failure"
    max_restarts: int = 3
    window_s: float = 60.0
    backoff_s: float = 1.0

    def wants_restart(self, exit_code: int) -> bool:
        return self.policy == "always" or (self.policy == "on-failure" and exit_code != 0)

    def delay(self, recent_restarts: int) -> float:
        return float(min(30.0, self.backoff_s * 2 ** max(0, recent_restarts)))


@dataclass(frozen=True)
class EncoderSpec:
    speaker: str
    source: str
    key_file: Path
    options: tuple[str, ...] = ()


@dataclass(frozen=True)
class DecoderSpec:
    name: str
    key_file: Path
    options: tuple[str, ...] = ()


@dataclass(frozen=True)
class ScaleSpec:
    """``[scale]``: several service instances behind nginx, sharing one PostgreSQL, one object
    store and one room-key secret, and build workers (``--builds queue``, docs/deploy.md).
    ``database_url`` and ``object_store_file`` ``None``: a PostgreSQL (Debian's server binaries)
    and a SeaweedFS ``weed server`` (``make seaweedfs``) of the deployment's own, started first."""

    instances: int = 2
    workers: int = 2
    database_url: str | None = None
    object_store_file: Path | None = None
    worker_options: tuple[str, ...] = ()


@dataclass(frozen=True)
class Deployment:
    """One machine's meeting: a zenoh router, the enrolment service, decoders and encoders of
    one tenant's room. Ports 0 are free loopback ports chosen by :func:`prepare`."""

    source: Path
    run_dir: Path
    tenant: str
    room: str
    restart: RestartPolicy
    router_kind: str = "python"
    router_port: int = 7447
    service_port: int = 8750
    service_data_dir: Path = Path("service-data")
    service_options: tuple[str, ...] = ()
    #: HTTPS in front of the service (deploy/nginx/, a certificate of the deployment's CA) on
    #: 127.0.0.1:``service_https_port``; the members reach the service there.
    service_https: bool = True
    service_https_port: int = 8751
    encoders: tuple[EncoderSpec, ...] = ()
    decoders: tuple[DecoderSpec, ...] = ()
    #: The meeting page (``[browser]``): the tenant's zenoh bridge on 127.0.0.1:``bridge_port``
    #: behind nginx, the page at ``https://localhost:<https_port>/meet/`` (needs ``service_https``).
    browser: bool = False
    bridge_port: int = 0
    #: Each process's log is rotated past this size, ``log_backups`` old ones kept.
    log_max_bytes: int = 10_000_000
    log_backups: int = 3
    #: ``[scale]``; ``None``: one service on its embedded defaults.
    scale: ScaleSpec | None = None


def load_deployment(path: Path) -> Deployment:
    """Read and check a deployment file; ``ValueError`` naming the file and the key."""
    path = Path(path)
    try:
        table = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ValueError(f"{path}: cannot read it: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None
    try:
        return parse_deployment(table, base=path.resolve().parent, source=path)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


class _Table:
    """One TOML table, read key by key with its type checked; unknown keys are an error."""

    def __init__(self, value: Any, where: str) -> None:
        if not isinstance(value, Mapping):
            raise ValueError(f"{where} must be a table")
        self.value, self.where, self.read = value, where, set[str]()

    def get(
        self, key: str, kind: type | tuple[type, ...], default: Any = None, *, required: bool = False
    ) -> Any:
        self.read.add(key)
        if key not in self.value:
            if required:
                raise ValueError(f"{self.where} {key} is missing")
            return default
        value = self.value[key]
        if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
            names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
            raise ValueError(f"{self.where} {key} must be a {names}, got {value!r}")
        return value

    def strings(self, key: str) -> tuple[str, ...]:
        values = self.get(key, list, [])
        if not all(isinstance(v, str) for v in values):
            raise ValueError(f"{self.where} {key} must be a list of strings")
        return tuple(values)

    def port(self, key: str, default: int) -> int:
        value = int(self.get(key, int, default))
        if not 0 <= value <= 65535:
            raise ValueError(f"{self.where} {key} must be a port (0 for a free one), got {value}")
        return value

    def done(self) -> None:
        unknown = sorted(set(self.value) - self.read)
        if unknown:
            raise ValueError(f"{self.where} unknown key(s): {', '.join(unknown)}")


def parse_deployment(table: Mapping[str, Any], *, base: Path, source: Path) -> Deployment:
    """The :class:`Deployment` of a parsed TOML document; relative paths under ``base``."""
    top = _Table(table, "the top level")
    meeting = _Table(top.get("meeting", dict, required=True), "[meeting]")
    restart_t = _Table(top.get("restart", dict, {}), "[restart]")
    router_t = _Table(top.get("router", dict, {}), "[router]")
    service_t = _Table(top.get("service", dict, {}), "[service]")
    logs_t = _Table(top.get("logs", dict, {}), "[logs]")
    browser_t = _Table(top.get("browser", dict, {}), "[browser]")
    scale_t = top.get("scale", dict, None)
    encoders_t = top.get("encoder", list, [])
    decoders_t = top.get("decoder", list, [])
    top.done()

    def path(value: str) -> Path:
        p = Path(value).expanduser()
        return p if p.is_absolute() else base / p

    tenant = meeting.get("tenant", str, required=True)
    room = meeting.get("room", str, required=True)
    check_name(tenant, what="tenant")
    run_dir = path(meeting.get("run_dir", str, "run"))
    meeting.done()
    policy = restart_t.get("policy", str, "on-failure")
    if policy not in RESTART_POLICIES:
        raise ValueError(f"[restart] policy must be one of {', '.join(RESTART_POLICIES)}, got {policy!r}")
    restart = RestartPolicy(
        policy=policy,
        max_restarts=int(restart_t.get("max_restarts", int, 3)),
        window_s=float(restart_t.get("window_s", (int, float), 60.0)),
        backoff_s=float(restart_t.get("backoff_s", (int, float), 1.0)),
    )
    restart_t.done()
    kind = router_t.get("kind", str, "python")
    if kind not in ("python", "zenohd"):
        raise ValueError(f"[router] kind must be python or zenohd, got {kind!r}")
    router_port = router_t.port("port", 7447)
    router_t.done()
    service_port = service_t.port("port", 8750)
    https = bool(service_t.get("https", bool, True))
    https_port = service_t.port("https_port", 8751)
    data_dir = path(service_t.get("data_dir", str, "service-data"))
    service_options = service_t.strings("options")
    service_t.done()
    log_max_bytes = int(logs_t.get("max_bytes", int, 10_000_000))
    log_backups = int(logs_t.get("backups", int, 3))
    if log_max_bytes < 4096 or log_backups < 1:
        raise ValueError("[logs] max_bytes must be at least 4096 and backups at least 1")
    logs_t.done()
    browser = bool(browser_t.get("enabled", bool, False))
    bridge_port = browser_t.port("bridge_port", 0)
    browser_t.done()
    if browser and not https:
        raise ValueError(
            "[browser] enabled needs [service] https = true: the page's zenoh goes through nginx"
        )
    encoders, decoders = _members(encoders_t, decoders_t, path)
    scale = None if scale_t is None else _scale(_Table(scale_t, "[scale]"), path, https=https)
    return Deployment(
        source=source,
        run_dir=run_dir,
        tenant=tenant,
        room=room,
        restart=restart,
        router_kind=kind,
        router_port=router_port,
        service_port=service_port,
        service_data_dir=data_dir,
        service_options=service_options,
        service_https=https,
        service_https_port=https_port,
        encoders=tuple(encoders),
        decoders=tuple(decoders),
        log_max_bytes=log_max_bytes,
        log_backups=log_backups,
        browser=browser,
        bridge_port=bridge_port,
        scale=scale,
    )


def _scale(table: _Table, path: Callable[[str], Path], *, https: bool) -> ScaleSpec:
    instances = int(table.get("instances", int, 2))
    workers = int(table.get("workers", int, 2))
    if not 1 <= instances <= 16 or not 0 <= workers <= 64:
        raise ValueError("[scale] instances must be 1 to 16 and workers 0 to 64")
    if instances > 1 and not https:
        raise ValueError("[scale] instances > 1 needs [service] https = true: nginx spreads the requests")
    database_url = table.get("database_url", str, None)
    if database_url is not None and not database_url.startswith("postgresql"):
        raise ValueError("[scale] database_url must be PostgreSQL's (postgresql+psycopg://...)")
    objects = table.get("object_store_file", str, None)
    options = table.strings("worker_options")
    table.done()
    return ScaleSpec(
        instances=instances,
        workers=workers,
        database_url=database_url,
        object_store_file=None if objects is None else path(objects),
        worker_options=options,
    )


def _members(
    encoders_t: list[Any], decoders_t: list[Any], path: Callable[[str], Path]
) -> tuple[list[EncoderSpec], list[DecoderSpec]]:
    """The ``[[encoder]]`` and ``[[decoder]]`` tables."""
    encoders = []
    for i, item in enumerate(encoders_t):
        e = _Table(item, f"[[encoder]] #{i + 1}")
        speaker = e.get("speaker", str, required=True)
        check_name(speaker, what="speaker")
        encoders.append(
            EncoderSpec(
                speaker=speaker,
                source=e.get("source", str, "demo"),
                key_file=path(e.get("key_file", str, required=True)),
                options=e.strings("options"),
            )
        )
        e.done()
    decoders = []
    for i, item in enumerate(decoders_t):
        d = _Table(item, f"[[decoder]] #{i + 1}")
        name = d.get("name", str, f"decoder-{i + 1}")
        check_name(name, what="decoder name")
        decoders.append(
            DecoderSpec(
                name=name, key_file=path(d.get("key_file", str, required=True)), options=d.strings("options")
            )
        )
        d.done()
    names = [e.speaker for e in encoders]
    if len(set(names)) != len(names):
        raise ValueError("[[encoder]] a speaker appears twice")
    if len({d.name for d in decoders}) != len(decoders):
        raise ValueError("[[decoder]] a name appears twice")
    return encoders, decoders


@dataclass(frozen=True)
class ScaledFiles:
    """What :func:`prepare` wrote and chose for ``[scale]``."""

    service_ports: tuple[int, ...]
    database_url: str
    room_key_file: Path
    object_store_file: Path
    #: The deployment's own PostgreSQL and weed: their command lines and ports (``None``: given).
    postgres_command: tuple[str, ...] | None = None
    postgres_port: int | None = None
    weed_command: tuple[str, ...] | None = None
    weed_s3_port: int | None = None


@dataclass(frozen=True)
class PreparedFiles:
    """What :func:`prepare` wrote in the run folder, and the ports it settled on."""

    router_config: Path
    admin_key: Path
    client_configs: Mapping[str, Path]
    router_port: int
    service_port: int
    ca_certificate: Path
    #: nginx's config and HTTPS port, or ``None`` without ``[service] https``.
    nginx_config: Path | None = None
    https_port: int | None = None
    #: The tenant's zenoh bridge (``[browser]``): its config and WebSocket port.
    bridge_config: Path | None = None
    bridge_port: int | None = None
    page_url: str | None = None
    scale: ScaledFiles | None = None

    @property
    def router_endpoint(self) -> str:
        return f"tls/localhost:{self.router_port}"

    @property
    def local_service_url(self) -> str:
        """The service itself, plain HTTP on the loopback (its readiness is checked there)."""
        return f"http://127.0.0.1:{self.service_port}"

    @property
    def service_url(self) -> str:
        """Where the members and the operator reach the service: HTTPS through nginx, else the
        loopback's plain HTTP."""
        return f"https://localhost:{self.https_port}" if self.https_port else self.local_service_url


def _prepare_nginx(
    deployment: Deployment,
    ca: CertificateAuthority,
    *,
    service_ports: Sequence[int],
    bridge_port: int | None,
) -> tuple[Path, int]:
    """nginx's config in front of the service (a certificate of the run's CA for localhost) and
    its HTTPS port; with the bridge, the tenant's ``/zenoh/`` route to it."""
    from launch.processes import find_nginx, nginx_config

    if find_nginx() is None:
        raise ValueError(
            "[service] https needs nginx (apt-get install -y nginx), or set https = false "
            "(plain HTTP on the loopback)"
        )
    https_port = deployment.service_https_port or _free_port()
    served = ca.issue("service-https", "localhost", dns_names=("localhost",))
    (deployment.run_dir / "nginx").mkdir(exist_ok=True)
    nginx = nginx_config(
        deployment.run_dir / "nginx",
        listen=https_port,
        service=service_ports,
        certificate=served.certificate,
        private_key=served.private_key,
        bridges=None if bridge_port is None else {deployment.tenant: bridge_port},
    )
    return nginx, https_port


def _prepare_bridge(
    deployment: Deployment, clients: Mapping[str, Path], router_port: int
) -> tuple[Path, int]:
    """The tenant's zenoh bridge for meeting pages: its config (the decoder's mTLS certificate
    of the ``bridge`` device) and its WebSocket port."""
    from transport.bridge import bridge_config, find_bridge

    if find_bridge() is None:
        raise ValueError("[browser] needs zenoh-bridge-remote-api (make bridge), or set enabled = false")
    port = deployment.bridge_port or _free_port()
    tls = json.loads(clients["bridge"].read_text())["transport"]["link"]["tls"]
    settings = bridge_config(tenant=deployment.tenant, connect=f"tls/localhost:{router_port}", tls=tls)
    return write_private(
        deployment.run_dir / "zenoh-bridge.json5", json.dumps(settings, indent=2).encode()
    ), port


def _prepare_scale(
    deployment: Deployment, scale: ScaleSpec, ca: CertificateAuthority, first_port: int
) -> ScaledFiles:
    """The room-key secret shared by the instances, and, unless given, a PostgreSQL cluster
    (made once, in ``run/postgres``) and a weed server with its S3 identity of the deployment's
    own, each speaking TLS with a certificate of the deployment's CA (the instances verify it)."""
    from service.rooms import room_secret

    run = deployment.run_dir
    ports = (first_port, *(_free_port() for _ in range(scale.instances - 1)))
    room_key = run / "room-keys.secret"
    room_secret(room_key)  # made, owner-only, when missing
    postgres_command = postgres_port = None
    database_url = scale.database_url
    if database_url is None:
        postgres_command, postgres_port = _prepare_postgres(run, ca)
        database_url = (
            f"postgresql+psycopg://postgres@localhost:{postgres_port}/postgres"
            f"?sslmode=verify-full&sslrootcert={ca.certificate_path}"
        )
    weed = s3_port = None
    objects = scale.object_store_file
    if objects is None:
        weed, s3_port, objects = _prepare_weed(run, ca)
    return ScaledFiles(
        service_ports=ports,
        database_url=database_url,
        room_key_file=room_key,
        object_store_file=objects,
        postgres_command=postgres_command,
        postgres_port=postgres_port,
        weed_command=weed,
        weed_s3_port=s3_port,
    )


def _prepare_postgres(run: Path, ca: CertificateAuthority) -> tuple[tuple[str, ...], int]:
    """The deployment's own cluster (``initdb`` at the first ``up``): its server's command and
    port. As root the server runs as ``postgres``, so the cluster lives in a folder of that user
    under /tmp, named in ``run/postgres.json``."""
    import os
    import tempfile

    from launch.postgres import find_postgres_bin, init_cluster, server_command, server_tls_files

    bindir = find_postgres_bin()
    if bindir is None:
        raise ValueError(
            "[scale] without database_url needs PostgreSQL's server binaries (apt-get install -y "
            "postgresql), or give database_url"
        )
    record = run / "postgres.json"
    if record.is_file():
        data = Path(json.loads(record.read_text())["data"])
    else:
        base = Path(tempfile.mkdtemp(prefix="facecodec-pg-")) if os.geteuid() == 0 else run / "postgres"
        data = base / "data"
        record.write_text(json.dumps({"data": str(data)}) + "\n")
    if not (data / "PG_VERSION").is_file():
        init_cluster(bindir, data)
    port = _free_port()
    issued = ca.issue("postgres", "localhost", dns_names=("localhost",))
    tls = server_tls_files(data, certificate=issued.certificate, private_key=issued.private_key)
    return tuple(server_command(bindir, data, port=port, tls=tls)), port


def _prepare_weed(run: Path, ca: CertificateAuthority) -> tuple[tuple[str, ...], int, Path]:
    """The deployment's own weed server (data in ``run/weed``), its S3 identity new at each
    ``up``: its command, S3 port and the service's object-store settings file."""
    from launch.objectstore import find_weed, free_weed_ports, weed_command, write_s3_identities

    if find_weed() is None:
        raise ValueError("[scale] without object_store_file needs weed (make seaweedfs), or give the file")
    (run / "weed" / "data").mkdir(parents=True, exist_ok=True)
    access_key, secret_key = "facecodec", secrets.token_urlsafe(30)
    identities = write_s3_identities(run / "weed" / "s3.json", access_key=access_key, secret_key=secret_key)
    ports = free_weed_ports()
    issued = ca.issue("weed-s3", "localhost", dns_names=("localhost",))
    tls = (issued.certificate, issued.private_key)
    command = weed_command(data_dir=run / "weed" / "data", s3_config=identities, ports=ports, tls=tls)
    settings = {
        "endpoint": f"https://localhost:{ports.s3}",
        "bucket": "facecodec",
        "access_key": access_key,
        "secret_key": secret_key,
        "ca_bundle": str(ca.certificate_path),
    }
    objects = write_private(run / "objects.json", json.dumps(settings).encode())
    return tuple(command), ports.s3, objects


def _free_port() -> int:
    from transport.config import free_loopback_port

    return free_loopback_port()


def prepare(deployment: Deployment, *, admin_key: str | None = None) -> PreparedFiles:
    """Write the run folder's CA, certificates, zenoh configs and admin key (every secret
    0600; the CA is reused when the folder has one, every device key is new)."""
    run = deployment.run_dir
    run.mkdir(parents=True, exist_ok=True)
    (run / "logs").mkdir(exist_ok=True)
    ca = CertificateAuthority(run / "certs")
    router_cert = ca.issue("router", "router.local", dns_names=("localhost", "router"))
    router_port = deployment.router_port or _free_port()
    service_port = deployment.service_port or _free_port()
    speakers = [f"{deployment.tenant}/{e.speaker}" for e in deployment.encoders]
    config = router_config(
        [deployment.tenant],
        listen=[f"tls/127.0.0.1:{router_port}"],
        certificate=str(router_cert.certificate),
        private_key=str(router_cert.private_key),
        ca=str(ca.certificate_path),
        mtls=True,
        speakers=speakers,
        tenant_encoders=False,
    )
    router_path = run / "router.json5"
    router_path.write_text(json.dumps(config, indent=2) + "\n")
    devices: dict[str, str] = {"service": subject_names("service")[1]}
    devices |= {
        f"decoder-{d.name}": subject_names("decoder", deployment.tenant)[1] for d in deployment.decoders
    }
    devices |= {
        f"encoder-{e.speaker}": subject_names("encoder", deployment.tenant, e.speaker)[1]
        for e in deployment.encoders
    }
    if deployment.browser:
        # The bridge is the tenant's pages' decoder at the router (transport/bridge.py).
        devices["bridge"] = subject_names("decoder", deployment.tenant)[1]
    clients = {}
    for device, common_name in devices.items():
        issued = ca.issue(device, common_name)
        tls = {
            "root_ca_certificate": str(ca.certificate_path),
            "enable_mtls": True,
            "connect_certificate": str(issued.certificate),
            "connect_private_key": str(issued.private_key),
        }
        clients[device] = write_private(
            run / f"zenoh-{device}.json5",
            json.dumps({"transport": {"link": {"tls": tls}}}, indent=2).encode(),
        )
    key = admin_key or secrets.token_urlsafe(32)
    admin = write_private(run / "admin.key", (key + "\n").encode())
    bridge, bridge_port = (
        _prepare_bridge(deployment, clients, router_port) if deployment.browser else (None, None)
    )
    scaled = (
        None if deployment.scale is None else _prepare_scale(deployment, deployment.scale, ca, service_port)
    )
    service_ports = (service_port,) if scaled is None else scaled.service_ports
    nginx, https_port = (
        _prepare_nginx(deployment, ca, service_ports=service_ports, bridge_port=bridge_port)
        if deployment.service_https
        else (None, None)
    )
    page = None
    if bridge is not None:
        page = f"https://localhost:{https_port}/meet/?tenant={deployment.tenant}&room={deployment.room}"
    return PreparedFiles(
        router_config=router_path,
        admin_key=admin,
        client_configs=clients,
        router_port=router_port,
        service_port=service_port,
        ca_certificate=ca.certificate_path,
        nginx_config=nginx,
        https_port=https_port,
        bridge_config=bridge,
        bridge_port=bridge_port,
        page_url=page,
        scale=scaled,
    )


@dataclass(frozen=True)
class ProcessSpec:
    """One process of the deployment: its command line, what tells it is ready (``port``:
    accepts on 127.0.0.1; ``http``: answers 200) and its group (``infrastructure`` starts
    first and stops last; ``members``: decoders, then encoders)."""

    name: str
    args: tuple[str, ...]
    group: str
    ready_port: int | None = None
    ready_url: str | None = None
    env: Mapping[str, str] = field(default_factory=dict)
    #: A file that must exist before the process starts (a member's API key file).
    needs_file: Path | None = None


def process_specs(deployment: Deployment, files: PreparedFiles, *, bin_dir: Path) -> list[ProcessSpec]:
    """The deployment's processes in start order: router, service (with ``[scale]``: PostgreSQL,
    weed, build workers, instances), nginx (with ``[service] https``), decoders, encoders."""
    from transport.zenohd import router_command

    def tool(name: str) -> str:
        return str(bin_dir / name)

    zenoh = ["--zenoh-mode", "client", "--zenoh-connect", files.router_endpoint]
    room = ["--tenant", deployment.tenant, "--room", deployment.room, "--service-url", files.service_url]
    specs = [
        ProcessSpec(
            "router",
            tuple(router_command(deployment.router_kind, files.router_config)),
            "infrastructure",
            ready_port=files.router_port,
            env={"RUST_LOG": "warn"},
        ),
    ]
    specs += _service_specs(deployment, files, tool("facecodec-service"), zenoh)
    # The members trust the deployment's CA for the service's HTTPS (Python's ssl reads it).
    member_env = {"SSL_CERT_FILE": str(files.ca_certificate)} if files.nginx_config else {}
    specs += _edge_specs(files)
    for d in deployment.decoders:
        config = files.client_configs[f"decoder-{d.name}"]
        specs.append(
            ProcessSpec(
                f"decoder-{d.name}",
                (
                    tool("facecodec-decoder"),
                    *room,
                    *("--api-key-file", str(d.key_file), *zenoh, "--zenoh-config", str(config)),
                    *d.options,
                ),
                "members",
                needs_file=d.key_file,
                env=member_env,
            )
        )
    for e in deployment.encoders:
        config = files.client_configs[f"encoder-{e.speaker}"]
        specs.append(
            ProcessSpec(
                f"encoder-{e.speaker}",
                (
                    tool("facecodec-encoder"),
                    *room,
                    *("--speaker", e.speaker, "--source", e.source, "--api-key-file", str(e.key_file)),
                    *zenoh,
                    *("--zenoh-config", str(config)),
                    *e.options,
                ),
                "members",
                needs_file=e.key_file,
                env=member_env,
            )
        )
    return specs


def _service_specs(
    deployment: Deployment, files: PreparedFiles, service: str, zenoh: list[str]
) -> list[ProcessSpec]:
    """The service: one instance on its embedded defaults, or with ``[scale]`` the deployment's
    PostgreSQL and weed (unless given), the build workers and the instances."""
    common = ("--zenoh-config", str(files.client_configs["service"]), "--log-level", "info")

    def instance(name: str, port: int, data_dir: Path, extra: tuple[str, ...]) -> ProcessSpec:
        return ProcessSpec(
            name,
            (
                service,
                *("--data-dir", str(data_dir), "--host", "127.0.0.1", "--port", str(port)),
                *("--admin-key-file", str(files.admin_key), *zenoh, *common, *extra),
                *deployment.service_options,
            ),
            "infrastructure",
            ready_url=f"http://127.0.0.1:{port}/healthz",
        )

    scaled = files.scale
    if scaled is None:
        return [instance("service", files.service_port, deployment.service_data_dir, ())]
    specs = []
    if scaled.postgres_command is not None:
        specs.append(
            ProcessSpec(
                "postgres", scaled.postgres_command, "infrastructure", ready_port=scaled.postgres_port
            )
        )
    if scaled.weed_command is not None:
        specs.append(
            ProcessSpec("weed", scaled.weed_command, "infrastructure", ready_port=scaled.weed_s3_port)
        )
    shared = ("--database-url", scaled.database_url, "--object-store-file", str(scaled.object_store_file))
    assert deployment.scale is not None
    for k in range(1, deployment.scale.workers + 1):
        worker = (service, "worker", "--data-dir", str(deployment.run_dir / f"worker-{k}"), *shared)
        specs.append(
            ProcessSpec(
                f"worker-{k}",
                (*worker, "--name", f"worker-{k}", *deployment.scale.worker_options),
                "infrastructure",
            )
        )
    for k, port in enumerate(scaled.service_ports, start=1):
        extra = (
            *shared,
            "--room-key-file",
            str(scaled.room_key_file),
            "--builds",
            "queue",
            "--instance",
            f"service-{k}",
        )
        specs.append(instance(f"service-{k}", port, deployment.service_data_dir / f"instance-{k}", extra))
    return specs


def _edge_specs(files: PreparedFiles) -> list[ProcessSpec]:
    """nginx (with ``[service] https``) and the tenant's zenoh bridge (with ``[browser]``)."""
    specs: list[ProcessSpec] = []
    if files.nginx_config is not None:
        from launch.processes import find_nginx

        specs.append(
            ProcessSpec(
                "nginx",
                (str(find_nginx()), "-c", str(files.nginx_config), "-g", "daemon off;"),
                "infrastructure",
                ready_port=files.https_port,
            )
        )
    if files.bridge_config is not None and files.bridge_port is not None:
        from transport.bridge import bridge_command

        specs.append(
            ProcessSpec(
                "bridge",
                tuple(bridge_command(files.bridge_config, ws_port=files.bridge_port)),
                "infrastructure",
                ready_port=files.bridge_port,
                env={"RUST_LOG": "warn"},
            )
        )
    return specs


def missing_key_files(deployment: Deployment) -> Sequence[str]:
    """The members whose API key file does not exist, each with how to make it."""
    problems = []
    for e in deployment.encoders:
        if not e.key_file.is_file():
            problems.append(
                f"encoder-{e.speaker}: waiting for its key file {e.key_file} (the speaker's own key: "
                f"POST /v1/speakers/{e.speaker}/keys with a key of tenant {deployment.tenant!r})"
            )
    for d in deployment.decoders:
        if not d.key_file.is_file():
            problems.append(
                f"decoder-{d.name}: waiting for its key file {d.key_file} (a key of tenant "
                f"{deployment.tenant!r}: POST /v1/tenants/{deployment.tenant}/keys with the admin key)"
            )
    return problems
