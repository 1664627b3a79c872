"""Shared fixtures: the shared reference folder, a small demo corpus, a demo speaker."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from encoder.corpus import EnrolmentCorpus
from encoder.demo.generate import DemoConfig, generate_demo_corpus

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


#: Session fixtures that render a corpus, generate a speaker or build container images (seconds
#: each): every test that uses one, directly or through another fixture, is ``slow``
#: (``make test-fast`` leaves it out).
SLOW_FIXTURES = frozenset(
    {
        "small_demo_corpus",
        "small_demo_corpus_b",
        "small_product_corpus",
        "small_product_corpus_b",
        "outside_speaker",
        "three_demo_delegates",
        "container_images",
    }
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


def pytest_configure(config: pytest.Config) -> None:
    # Tests hold many connections at once (1,000 half-open or idle ones in the issue-25 tests);
    # the processes they start inherit the limit.
    from transport.process_limits import raise_open_files_limit

    raise_open_files_limit()


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--write-golden",
        action="store_true",
        help="write tests/vectors/golden/ anew from this tree's output (then commit them, saying why)",
    )


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """``../shared`` beside the checkout (reference material and fixtures), or skip."""
    if not SHARED.is_dir():
        pytest.skip(f"the shared reference folder {SHARED} is absent; tests that read it are skipped")
    return SHARED


@pytest.fixture(scope="session")
def outside_speaker(shared_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A speaker folder of the independent hold-out generator (``../shared/outside``, seed 106,
    a development seed; about 30 s), or skip when the generator is absent."""
    import subprocess
    import sys

    script = shared_dir / "outside" / "holdout.py"
    if not script.is_file():
        pytest.skip(f"the hold-out generator {script} is absent; tests of outside speakers are skipped")
    out = tmp_path_factory.mktemp("outside") / "seed-106"
    run = subprocess.run(
        [sys.executable, str(script), "generate", "--out", str(out), "--seed", "106"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        timeout=600,
        check=False,
    )
    if run.returncode != 0:
        # A failing generator is a failure of the test environment, said with its own words.
        pytest.fail(f"the hold-out generator {script} failed (exit {run.returncode}):\n{run.stderr[-2000:]}")
    return out


@pytest.fixture(scope="session")
def small_demo_corpus(tmp_path_factory: pytest.TempPathFactory) -> EnrolmentCorpus:
    """A real demo corpus with all 55 visemes and short sequences (rendered once per session)."""
    root = tmp_path_factory.mktemp("demo") / "corpus"
    return generate_demo_corpus(
        root, DemoConfig(n_headmotion_frames=12, n_teleconference_frames=6, beads="paper")
    )


@pytest.fixture(scope="session")
def small_demo_corpus_b(tmp_path_factory: pytest.TempPathFactory) -> EnrolmentCorpus:
    """The second demo speaker (``demo-b``, another anatomy) as :func:`small_demo_corpus`."""
    root = tmp_path_factory.mktemp("demo-b") / "corpus"
    config = DemoConfig(
        seed=1, speaker_id="demo-b", n_headmotion_frames=12, n_teleconference_frames=6, beads="paper"
    )
    return generate_demo_corpus(root, config)


def _small_product_corpus(tmp_path_factory: pytest.TempPathFactory, name: str) -> EnrolmentCorpus:
    from dataclasses import replace

    from encoder.demo.generate import DEMO_SPEAKERS

    root = tmp_path_factory.mktemp(name) / "corpus"
    return generate_demo_corpus(root, replace(DEMO_SPEAKERS[name], n_conversation_frames=12))


@pytest.fixture(scope="session")
def small_product_corpus(tmp_path_factory: pytest.TempPathFactory) -> EnrolmentCorpus:
    """``demo-a`` as the product meets people: bead-free, photographic skin, cluttered background,
    all 55 visemes and a 12-frame ``conversation``."""
    return _small_product_corpus(tmp_path_factory, "demo-a")


@pytest.fixture(scope="session")
def small_product_corpus_b(tmp_path_factory: pytest.TempPathFactory) -> EnrolmentCorpus:
    """``demo-b`` as :func:`small_product_corpus`."""
    return _small_product_corpus(tmp_path_factory, "demo-b")


@pytest.fixture(scope="session")
def three_demo_delegates(tmp_path_factory: pytest.TempPathFactory):
    """Delegate models (geometry and tex_lin) of three different demo speakers (seeds 0, 1, 2:
    different anatomies, so different meshes and textures), keyed by speaker id."""
    from tests.helpers.factories import delegate_model

    models = {}
    for seed, name in enumerate(("demo-a", "demo-b", "demo-c")):
        root = tmp_path_factory.mktemp(name) / "corpus"
        corpus = generate_demo_corpus(
            root,
            DemoConfig(
                seed=seed, speaker_id=name, n_headmotion_frames=2, n_teleconference_frames=2, beads="paper"
            ),
        )
        models[name] = delegate_model(corpus)
    return models


@pytest.fixture(scope="module")
def built_model_file(small_product_corpus, tmp_path_factory) -> Path:
    """The small bead-free demo-a's full model (geometry, tracking ladder, tex_lin) as a file."""
    from encoder.corpus import load_image
    from encoder.modelling.speaker import build_speaker_model
    from transport.artifact_files import save_artifact

    corpus = small_product_corpus
    model, _ = build_speaker_model(corpus, [load_image(p) for p in corpus.visemes.image_paths])
    return save_artifact(tmp_path_factory.mktemp("model") / "demo-a.fcmodel", model)


@pytest.fixture
def start_service(tmp_path) -> Iterator:
    """``start_service(*options)``: a real facecodec-service (uvicorn) with those options; the
    API, its data directory and its log."""
    from launch.processes import ProcessGroup
    from tests.helpers.service import ADMIN_KEY, Api
    from tests.helpers.waiting import free_port

    with ProcessGroup(tmp_path / "logs", drop_env_prefix="FACECODEC_") as group:

        def start(*options: str) -> tuple[Api, Path, Path]:
            port = free_port()
            data = tmp_path / "data"
            proc = group.start_module(
                "service",
                "service",
                *("--data-dir", str(data), "--port", str(port), "--no-zenoh", "--workers", "1"),
                *options,
                env={"FACECODEC_ADMIN_KEY": ADMIN_KEY},
            )
            group.wait_http(proc, f"http://127.0.0.1:{port}/healthz")
            return Api(f"http://127.0.0.1:{port}"), data, tmp_path / "logs" / "service.log"

        yield start
