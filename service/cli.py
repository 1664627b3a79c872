"""``facecodec-service``: run the enrolment service with uvicorn; ``facecodec-service worker``:
run a build worker of the task queue (``service/build_queue.py``).

The admin key comes from ``--admin-key-file``, else ``FACECODEC_ADMIN_KEY_FILE``, else
``FACECODEC_ADMIN_KEY``; a missing or trivially weak key refuses to start unless ``--dev``, which
generates one and prints it. ``DATABASE_URL`` (or ``--database-url``) selects PostgreSQL instead
of SQLite in the data directory. This module is the only one that reads the environment.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from pathlib import Path
from typing import Any

from service.rooms import room_secret
from service.settings import (
    ServiceSettings,
    WeakAdminKeyError,
    check_admin_key,
    development_admin_key,
)
from service.storage.objects import object_store_settings
from transport.logs import add_log_arguments, configure_logging
from transport.options import ZenohOptions, add_version_argument, add_zenoh_arguments, zenoh_options

log = logging.getLogger("facecodec.service")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="facecodec-service", description="facecodec enrolment service (REST + zenoh)"
    )
    add_version_argument(p)
    p.add_argument(
        "--data-dir", type=Path, default=Path("data/service"), help="database, blobs (default data/service)"
    )
    p.add_argument("--host", default="127.0.0.1", help="HTTP listen address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8750, help="HTTP port (default 8750)")
    p.add_argument("--admin-key-file", type=Path, help="file holding the admin key (one line)")
    p.add_argument(
        "--database-url", help="SQLAlchemy URL (default: SQLite in the data dir; env DATABASE_URL)"
    )
    p.add_argument("--dev", action="store_true", help="development: accept a weak admin key, or generate one")
    _add_build_arguments(p)
    p.add_argument(
        "--retention-days",
        type=float,
        default=7.0,
        help="failed and cancelled jobs and their corpora are removed after this (default 7)",
    )
    p.add_argument(
        "--tenant-quota-mb",
        type=int,
        default=4096,
        help="storage of each tenant's corpora and models (default 4096)",
    )
    p.add_argument(
        "--max-uploads-per-tenant",
        type=int,
        default=2,
        help="uploads of one tenant in progress at once (beyond: 429; default 2)",
    )
    p.add_argument(
        "--upload-idle-timeout",
        type=float,
        default=30.0,
        help="the longest pause in an upload's body, s (beyond: 408; default 30)",
    )
    p.add_argument(
        "--upload-time-limit",
        type=float,
        default=900.0,
        help="the longest an upload may take, s (beyond: 408; default 900)",
    )
    p.add_argument(
        "--min-free-mb",
        type=int,
        default=64,
        help="/healthz answers 503 below this much free space (default 64)",
    )
    p.add_argument("--max-upload-mb", type=int, default=512, help="corpus upload limit in MiB (default 512)")
    add_zenoh_arguments(p, modes=("peer", "client", "router"), default_mode="peer", old_names=False)
    p.add_argument("--no-zenoh", action="store_true", help="do not distribute models over zenoh")
    p.add_argument(
        "--senders-need-speaker-keys",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="rooms admit a sender only with its speaker's own key, tenant keys only receive (the "
        "default); --no-senders-need-speaker-keys lets tenant keys send too, while a deployment moves "
        "to a key per speaker (docs/deploy.md)",
    )
    p.add_argument(
        "--instance", default="main", help="name of this instance in its liveliness token (default main)"
    )
    add_log_arguments(p)
    _add_connection_arguments(p)
    return p


def _add_build_arguments(p: argparse.ArgumentParser) -> None:
    """Where and within which limits models are built (service/jobs.py)."""
    p.add_argument("--workers", type=int, default=2, help="concurrent model builds (default 2)")
    p.add_argument("--queue-size", type=int, default=8, help="builds that may wait (default 8)")
    p.add_argument(
        "--builds",
        choices=("local", "queue"),
        default="local",
        help="where jobs are built: local, in this process's --workers threads (default); queue, on "
        "the task queue in PostgreSQL, by facecodec-service worker processes on any host",
    )
    p.add_argument(
        "--build-memory-mb",
        type=int,
        default=2048,
        help="memory limit of each build, MB (default 2048; 0: none)",
    )
    p.add_argument(
        "--build-time-limit", type=float, default=120.0, help="time limit of each build, s (default 120)"
    )


def _add_connection_arguments(p: argparse.ArgumentParser) -> None:
    """The bounds of the HTTP edge (service/http_protocol.py, docs/service.md)."""
    p.add_argument(
        "--max-connections",
        type=int,
        default=4096,
        help="concurrent connections uvicorn serves (beyond: 503; default 4096)",
    )
    p.add_argument(
        "--max-connections-per-address",
        type=int,
        default=64,
        help="connections one client address may hold (more are closed; default 64)",
    )
    p.add_argument(
        "--trusted-proxy",
        action="append",
        default=[],
        metavar="ADDRESS",
        help="the reverse proxy's address, exempt from the per-address limit (repeatable)",
    )
    p.add_argument(
        "--header-timeout",
        type=float,
        default=10.0,
        help="a request's headers must arrive within this many s (else closed; default 10)",
    )
    p.add_argument(
        "--max-event-streams",
        type=int,
        default=8,
        help="progress-event streams one tenant may hold open (beyond: 429; default 8)",
    )
    p.add_argument(
        "--web-dir",
        type=Path,
        help="the built meeting page, served at /meet/ (default: web/dist of this checkout, when built)",
    )
    p.add_argument(
        "--room-key-file",
        type=Path,
        help="the room-key secret sealing the rooms' keys in the database (64 hex digits, owner-only; "
        "made when missing; default <data-dir>/room-keys.secret): every instance on one database "
        "needs the same file",
    )
    p.add_argument(
        "--object-store-file",
        type=Path,
        help="keep blobs (corpora, models) in an S3-compatible bucket: its owner-only JSON settings "
        '({"endpoint", "bucket", "access_key", "secret_key", ...}); default: files in the data dir',
    )
    p.add_argument(
        "--metrics-key-file",
        type=Path,
        help="the bearer token of GET /metrics (else FACECODEC_METRICS_KEY; else the admin key reads them)",
    )


def _built_page() -> Path | None:
    """The meeting page ``make web`` built beside this checkout, if it did."""
    built = Path(__file__).resolve().parents[1] / "web" / "dist"
    return built if (built / "index.html").is_file() else None


def _admin_key(args: argparse.Namespace) -> str | None:
    path = args.admin_key_file or (
        Path(os.environ["FACECODEC_ADMIN_KEY_FILE"]) if os.environ.get("FACECODEC_ADMIN_KEY_FILE") else None
    )
    if path is not None:
        try:
            return path.read_text(encoding="utf-8").strip()
        except OSError as exc:
            raise WeakAdminKeyError(f"cannot read the admin key file {path}: {exc.strerror}") from None
    return os.environ.get("FACECODEC_ADMIN_KEY") or None


def _metrics_key(args: argparse.Namespace) -> str | None:
    if args.metrics_key_file is not None:
        try:
            return str(args.metrics_key_file.read_text(encoding="utf-8").strip())
        except OSError as exc:
            raise WeakAdminKeyError(
                f"cannot read the metrics key file {args.metrics_key_file}: {exc.strerror}"
            ) from None
    return os.environ.get("FACECODEC_METRICS_KEY") or None


def _check_files(args: argparse.Namespace) -> None:
    """Refuse a bad room-key secret or object-store file now (``ValueError``), not at start-up."""
    try:
        if args.room_key_file is not None:
            room_secret(args.room_key_file)
        if args.object_store_file is not None:
            object_store_settings(args.object_store_file)
    except OSError as exc:
        raise ValueError(f"cannot read {exc.filename}: {exc.strerror}") from None


def _settings(args: argparse.Namespace, key: str, zenoh: ZenohOptions | None) -> ServiceSettings:
    """The service's settings from its command line (``ValueError`` for values out of range)."""
    return ServiceSettings(
        data_dir=args.data_dir,
        admin_key=key,
        database_url=args.database_url or os.environ.get("DATABASE_URL") or None,
        dev=args.dev,
        max_upload_bytes=args.max_upload_mb << 20,
        workers=args.workers,
        queue_size=args.queue_size,
        metrics_key=_metrics_key(args),
        retention_days=args.retention_days,
        tenant_quota_mb=args.tenant_quota_mb,
        max_uploads_per_tenant=args.max_uploads_per_tenant,
        upload_idle_timeout_s=args.upload_idle_timeout,
        upload_time_limit_s=args.upload_time_limit,
        max_event_streams_per_tenant=args.max_event_streams,
        max_event_streams=max(64, args.max_event_streams),
        senders_need_speaker_keys=args.senders_need_speaker_keys,
        min_free_mb=args.min_free_mb,
        build_memory_mb=args.build_memory_mb,
        build_time_limit_s=args.build_time_limit,
        zenoh=zenoh,
        instance=args.instance,
        web_dir=args.web_dir if args.web_dir is not None else _built_page(),
        room_key_file=args.room_key_file,
        object_store_file=args.object_store_file,
        builds=args.builds,
    )


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["worker"]:
        return worker_main(argv[1:])
    if argv[:1] == ["migrate"]:
        return migrate_main(argv[1:])
    args = _parser().parse_args(argv)
    configure_logging(args.log_level, json_lines=args.log_json)
    try:
        key = _admin_key(args)
        if args.dev:
            if not key:
                key = development_admin_key()
                print(
                    f"facecodec-service: --dev without an admin key; generated one: {key}",
                    file=sys.stderr,
                    flush=True,
                )
        else:
            check_admin_key(key)
        assert key is not None
        zenoh: ZenohOptions | None = zenoh_options(args)  # the file checked even with --no-zenoh
        if args.no_zenoh:
            zenoh = None
        settings = _settings(args, key, zenoh)
        _check_files(args)
    except (WeakAdminKeyError, ValueError) as exc:
        print(f"facecodec-service: refusing to start: {exc}", file=sys.stderr)
        return 2

    import uvicorn

    from service.api import create_app
    from transport.process_limits import raise_open_files_limit

    if settings.zenoh is not None:
        # The router is tried before the HTTP side starts: one line when it cannot be reached,
        # not the app's start-up traceback.
        from transport.session import RouterUnreachableError, open_zenoh_session

        try:
            open_zenoh_session(settings.zenoh.config()).close()
        except RouterUnreachableError as exc:
            print(f"facecodec-service: {exc} (or start the service with --no-zenoh)", file=sys.stderr)
            return 2
    raise_open_files_limit()  # each connection, idle ones included, holds a file descriptor
    # uvicorn shuts down gracefully on SIGINT/SIGTERM, then re-raises the signal to the handler
    # that was installed before it; this one lets main() return, so a requested stop exits 0.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: None)
    try:
        config = _uvicorn_config(args, create_app(settings))
    except ValueError as exc:
        print(f"facecodec-service: refusing to start: {exc}", file=sys.stderr)
        return 2
    server = uvicorn.Server(config)
    server.run()
    return 0 if server.started else 1


def _worker_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="facecodec-service worker",
        description="a build worker: takes model builds from the task queue in PostgreSQL, one at a time",
    )
    add_version_argument(p)
    p.add_argument(
        "--data-dir",
        type=Path,
        default=Path("data/worker"),
        help="the builds' working directories, and the blobs when there is no object store (then: the "
        "service's data dir, on its host) (default data/worker)",
    )
    p.add_argument("--database-url", help="the service's PostgreSQL (SQLAlchemy URL; env DATABASE_URL)")
    p.add_argument(
        "--object-store-file",
        type=Path,
        help="the service's object store settings (owner-only JSON), the same file as its instances'",
    )
    p.add_argument(
        "--build-memory-mb", type=int, default=2048, help="memory limit of each build, MB (default 2048)"
    )
    p.add_argument(
        "--build-time-limit", type=float, default=120.0, help="time limit of each build, s (default 120)"
    )
    p.add_argument("--name", default="worker", help="this worker's name in the logs (default worker)")
    add_log_arguments(p)
    return p


def worker_main(argv: list[str]) -> int:
    """``facecodec-service worker``: build jobs from the queue until SIGINT or SIGTERM."""
    args = _worker_parser().parse_args(argv)
    configure_logging(args.log_level, json_lines=args.log_json)
    from service.build_queue import libpq_conninfo
    from service.builds import BuildLimits

    database_url = args.database_url or os.environ.get("DATABASE_URL") or ""
    try:
        libpq_conninfo(database_url)
        limits = BuildLimits(memory_mb=args.build_memory_mb, time_limit_s=args.build_time_limit)
        objects = None if args.object_store_file is None else object_store_settings(args.object_store_file)
    except (ValueError, OSError) as exc:
        print(f"facecodec-service worker: refusing to start: {exc}", file=sys.stderr)
        return 2
    from service.build_queue import run_worker
    from service.store import Store

    store = Store(args.data_dir, database_url=database_url, object_store=objects)
    try:
        run_worker(store, database_url=database_url, limits=limits, work_dir=store.work_dir, name=args.name)
    finally:
        store.close()
    return 0


def migrate_main(argv: list[str]) -> int:
    """``facecodec-service migrate``: an embedded deployment into a scaled one (service/migrate.py)."""
    p = argparse.ArgumentParser(
        prog="facecodec-service migrate",
        description="copy a stopped embedded deployment (SQLite, blobs in its data dir) into an empty "
        "scaled one (PostgreSQL, an object store)",
    )
    p.add_argument("--from-data-dir", type=Path, required=True, help="the embedded service's data dir")
    p.add_argument("--from-database-url", help="its database, if not the SQLite in its data dir")
    p.add_argument("--to-database-url", required=True, help="the scaled deployment's PostgreSQL")
    p.add_argument("--to-object-store-file", type=Path, help="its object store's settings (owner-only JSON)")
    p.add_argument(
        "--to-data-dir",
        type=Path,
        default=Path("data/migrated"),
        help="local files of the copy (default data/migrated)",
    )
    add_log_arguments(p)
    args = p.parse_args(argv)
    configure_logging(args.log_level, json_lines=args.log_json)
    if not (args.from_data_dir / "facecodec.sqlite3").is_file() and args.from_database_url is None:
        print(f"facecodec-service migrate: no embedded deployment in {args.from_data_dir}", file=sys.stderr)
        return 2
    try:
        objects = (
            None if args.to_object_store_file is None else object_store_settings(args.to_object_store_file)
        )
    except (ValueError, OSError) as exc:
        print(f"facecodec-service migrate: refusing: {exc}", file=sys.stderr)
        return 2
    from service.migrate import MigrationError, migrate_deployment
    from service.store import Store

    source = Store(args.from_data_dir, database_url=args.from_database_url)
    target = Store(args.to_data_dir, database_url=args.to_database_url, object_store=objects)
    try:
        report = migrate_deployment(source, target, progress=lambda line: print(line, file=sys.stderr))
    except MigrationError as exc:
        print(f"facecodec-service migrate: {exc}", file=sys.stderr)
        return 1
    finally:
        source.close()
        target.close()
    secret = args.from_data_dir / "room-keys.secret"
    print(
        f"migrated: {sum(report.rows.values())} rows, {report.blobs_sent} blobs sent "
        f"({report.blobs_present} present). Give every instance --room-key-file {secret} "
        "(the rooms' keys are sealed with it)."
    )
    return 0


def _uvicorn_config(args: argparse.Namespace, app: Any) -> Any:
    """uvicorn's configuration of the service (``ValueError`` for bounds out of range)."""
    import uvicorn

    from service.http_protocol import bounded_protocol

    # uvicorn's bounds: h11 (whatever else is installed) with at most 16 KB of request line and
    # headers, which bounds their count too; the headers within --header-timeout and at most
    # --max-connections-per-address per client address (service/http_protocol.py); idle
    # keep-alive connections closed after 5 s; at most --max-connections at once (beyond,
    # 503); in-flight requests finished within 30 s of a stop. deploy/nginx/ in front adds TLS
    # and per-address and per-key request rates.
    protocol = bounded_protocol(
        header_timeout_s=args.header_timeout,
        per_address=args.max_connections_per_address,
        trusted=frozenset(args.trusted_proxy),
    )
    config = uvicorn.Config(
        app,
        host=args.host,
        port=args.port,
        log_level=args.log_level,
        log_config=None,  # uvicorn's lines through this process's logging (transport/logs.py)
        access_log=False,  # one line per request from service/request_log.py instead
        http=protocol,
        timeout_keep_alive=5,
        h11_max_incomplete_event_size=16 * 1024,
        limit_concurrency=args.max_connections,
        backlog=4096,
        timeout_graceful_shutdown=30,
    )
    return config


if __name__ == "__main__":
    sys.exit(main())
