"""Helpers for the service tests: corpus archives (good and bad), free ports, polling."""

from __future__ import annotations

import io
import json
import os
import shutil
import socket
import tarfile
import time
import zipfile
from collections.abc import Callable
from pathlib import Path

ADMIN_KEY = "tk-Jq8vR2mXw7LpZ4sKd9TbN6yHc3FgA5eU"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def zip_folder(folder: Path, *, visemes_only: bool = True) -> bytes:
    """The corpus folder as a zip (without its sequences by default: enrolment needs visemes)."""
    manifest = json.loads((folder / "manifest.json").read_text())
    if visemes_only:
        manifest["sequences"] = []
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as zf:
        for path in sorted(folder.rglob("*")):
            rel = path.relative_to(folder).as_posix()
            if path.is_dir() or rel == "manifest.json" or (visemes_only and rel.startswith("sequences/")):
                continue
            zf.write(path, rel)
        zf.writestr("manifest.json", json.dumps(manifest))
    return buffer.getvalue()


def tar_folder(folder: Path) -> bytes:
    """The whole corpus folder (sequences too) as a .tar.gz with one top folder."""
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:gz") as tf:
        for path in sorted(folder.rglob("*")):
            tf.add(path, arcname=f"corpus/{path.relative_to(folder).as_posix()}", recursive=False)
    return buffer.getvalue()


def mutated_corpus(source: Path, target: Path, mutate: Callable[[Path, dict], None]) -> bytes:
    """Copy the corpus, let ``mutate(folder, manifest)`` change it, and zip it."""
    shutil.copytree(source, target)
    manifest = json.loads((target / "manifest.json").read_text())
    manifest["sequences"] = []
    mutate(target, manifest)
    (target / "manifest.json").write_text(json.dumps(manifest))
    return zip_folder(target, visemes_only=False)


def wait_for(predicate: Callable[[], object], *, timeout: float, interval: float = 0.2) -> object:
    """Poll ``predicate`` until it returns something truthy (bounded by ``timeout``)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise TimeoutError(f"condition not met within {timeout} s")


def files_under(root: Path) -> list[Path]:
    """Every file below ``root`` (os.walk tolerates directories vanishing meanwhile)."""
    return sorted(Path(d) / f for d, _, names in os.walk(root) for f in names)
