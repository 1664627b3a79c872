"""Corpus archives (good and bad) and file listings for the tests."""

from __future__ import annotations

import io
import json
import os
import shutil
import tarfile
from collections.abc import Callable
from pathlib import Path

from encoder.corpus import pack_corpus_archive


def zip_folder(folder: Path, *, visemes_only: bool = True) -> bytes:
    """The corpus folder as a zip (without its sequences by default: enrolment needs visemes)."""
    return pack_corpus_archive(folder, sequences=not visemes_only)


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


def files_under(root: Path) -> list[Path]:
    """Every file below ``root`` (os.walk tolerates directories vanishing meanwhile)."""
    return sorted(Path(d) / f for d, _, names in os.walk(root) for f in names)
