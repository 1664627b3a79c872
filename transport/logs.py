"""How every facecodec process logs: the standard library's ``logging`` (no dependency, and
every library here logs through it already), one line per event with a UTC timestamp and the
level, or one JSON object per line for a log shipper (``--log-json``). Third-party loggers that
only narrate their own start-up (alembic's migration plugins) are held to warnings.

A line's fields, in both forms: ``time`` (ISO 8601, UTC, milliseconds), ``level``, ``logger``,
``message``, and whatever the call passed as ``extra`` (a request's method, path, status, ...).
Secrets are never passed: a request line names the tenant, never the key.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from typing import Any

__all__ = ["JsonFormatter", "add_log_arguments", "configure_logging"]

#: Loggers quiet below WARNING at the default level (their INFO lines are not the operator's).
QUIET = ("alembic", "alembic.runtime.migration", "alembic.runtime.plugins", "multipart", "PIL")
#: A record's own attributes, and uvicorn's coloured copy of its message: not extras.
_STANDARD = set(logging.LogRecord("", 0, "", 0, "", (), None).__dict__) | {
    "message",
    "asctime",
    "color_message",
}


def _timestamp(record: logging.LogRecord) -> str:
    seconds = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
    return f"{seconds}.{int(record.msecs):03d}Z"


class TextFormatter(logging.Formatter):
    """``2026-12-24T03:58:00.123Z INFO facecodec.service: message key=value ...``"""

    def __init__(self, prefix: str = "") -> None:
        super().__init__()
        self.prefix = prefix

    def format(self, record: logging.LogRecord) -> str:
        extra = " ".join(f"{k}={v}" for k, v in record.__dict__.items() if k not in _STANDARD)
        text = f"{_timestamp(record)} {record.levelname} {self.prefix or record.name}: {record.getMessage()}"
        if extra:
            text += f" ({extra})"
        if record.exc_info:
            text += "\n" + self.formatException(record.exc_info)
        return text


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ``time``, ``level``, ``logger``, ``message`` and the extras."""

    def format(self, record: logging.LogRecord) -> str:
        doc: dict[str, Any] = {
            "time": _timestamp(record),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
        }
        doc.update({k: v for k, v in record.__dict__.items() if k not in _STANDARD})
        if record.exc_info:
            doc["exception"] = self.formatException(record.exc_info)
        return json.dumps(doc, default=str)


def configure_logging(level: str = "info", *, json_lines: bool = False, prefix: str = "") -> None:
    """Log to stderr at ``level`` (``debug``, ``info``, ``warning``, ``error``), as text lines
    (``prefix`` in place of the logger's name, e.g. ``facecodec-encoder [demo-a]``) or JSON."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter() if json_lines else TextFormatter(prefix))
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level.upper())
    for name in QUIET:
        logging.getLogger(name).setLevel(max(logging.WARNING, root.level))


def add_log_arguments(parser: argparse.ArgumentParser, *, default: str = "info") -> None:
    """``--log-level`` and ``--log-json`` (every long-running command has them)."""
    parser.add_argument(
        "--log-level",
        default=default,
        choices=("debug", "info", "warning", "error"),
        help=f"the least important log lines shown (default {default})",
    )
    parser.add_argument(
        "--log-json", action="store_true", help="log one JSON object per line (for a log shipper)"
    )
