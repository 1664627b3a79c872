"""Shared fixtures: the shared reference folder, a small demo corpus, a demo speaker."""

from __future__ import annotations

from pathlib import Path

import pytest

from encoder.corpus import EnrolmentCorpus
from encoder.demo.generate import DemoConfig, generate_demo_corpus

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """``../shared`` beside the checkout (reference material and fixtures), or skip."""
    if not SHARED.is_dir():
        pytest.skip(f"the shared reference folder {SHARED} is absent; tests that read it are skipped")
    return SHARED


@pytest.fixture(scope="session")
def small_demo_corpus(tmp_path_factory: pytest.TempPathFactory) -> EnrolmentCorpus:
    """A real demo corpus with all 55 visemes and short sequences (rendered once per session)."""
    root = tmp_path_factory.mktemp("demo") / "corpus"
    return generate_demo_corpus(root, DemoConfig(n_headmotion_frames=12, n_teleconference_frames=6))
