"""Processes of a meeting for the end-to-end tests: each a real console program in a subprocess
on loopback ports, with its output in a log file, stopped at the end whatever happens."""

from __future__ import annotations

import json
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

from launch.processes import ProcessGroup
from tests.service.helpers import free_port, wait_for

__all__ = ["Procs", "free_port", "wait_for"]


class Procs(ProcessGroup):
    """The tests' processes: :class:`launch.processes.ProcessGroup` without ``FACECODEC_*``."""

    def __init__(self, log_dir: Path) -> None:
        super().__init__(log_dir, drop_env_prefix="FACECODEC_")


@pytest.fixture
def procs(tmp_path) -> Iterator[Procs]:
    p = Procs(tmp_path)
    try:
        yield p
    finally:
        p.stop_all()


def get_json(url: str) -> object:
    with urllib.request.urlopen(url, timeout=5) as r:
        return json.loads(r.read())


def demo_data_dir(tmp_path, *corpora) -> Path:
    """A data folder where ``ensure_demo_corpus(data, name)`` finds each of these small demo
    corpora under its speaker id."""
    data = tmp_path / "data"
    for corpus in corpora:
        (data / corpus.speaker_id).mkdir(parents=True)
        (data / corpus.speaker_id / "corpus").symlink_to(Path(corpus.root).resolve())
    return data


def wait_speakers(url: str, predicate, *, timeout: float) -> dict:
    def check():
        try:
            state = get_json(url + "speakers.json")
        except OSError:
            return None
        return state if predicate(state) else None

    return wait_for(check, timeout=timeout, interval=0.05)


@pytest.fixture(scope="module")
def built_model_file(small_product_corpus, tmp_path_factory) -> Path:
    """The small bead-free demo-a's full model (geometry, tracking ladder, tex_lin) as a file."""
    from encoder.corpus import load_image
    from encoder.modelling.speaker import build_speaker_model
    from transport.artifact_files import save_artifact

    corpus = small_product_corpus
    model, _ = build_speaker_model(corpus, [load_image(p) for p in corpus.visemes.image_paths])
    return save_artifact(tmp_path_factory.mktemp("model") / "demo-a.fcmodel", model)
