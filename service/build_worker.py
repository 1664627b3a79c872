"""One model build in a process of its own: ``python -m service.build_worker``.

:class:`service.builds.JobBuilder` starts one per job (a build of a hostile corpus must not
take the service's memory, and cancelling must stop it at once). The worker limits its own
memory (``RLIMIT_DATA``, the heap and anonymous mappings) before it reads anything, reads the
corpus the request validated, decodes its images, builds the model and writes into ``--out``:

``model.fcmodel``
    The artifact bytes (on success only).
``result.json``
    ``{"state": "succeeded", "report": ..., "version_id": ..., "peak_rss_mb": ...}`` or
    ``{"state": "failed", "kind": "quality" | "corpus" | "memory" | "internal", "error": ...,
    "report": ... (quality only), "peak_rss_mb": ...}``.

Progress goes to stdout, one JSON line per build step (``{"stage": ..., "fraction": ...}``).
The parent enforces the time limit and cancellation by killing the process; it reads nothing
but these files and lines (JSON, never pickle).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import traceback
from dataclasses import replace
from pathlib import Path

from service.build_result import BuildResult


def _peak_rss_mb() -> float:
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)


def _write_result(out: Path, result: BuildResult) -> None:
    tmp = out / "result.json.tmp"
    tmp.write_text(json.dumps(replace(result, peak_rss_mb=_peak_rss_mb()).to_json()))
    tmp.replace(out / "result.json")


#: The exit code of a build whose service went away (nobody reads it; it is for the log).
PARENT_GONE_EXIT = 3


def _end_with_parent(parent_pid: int) -> None:
    """Have the kernel kill this process when its parent dies (Linux's ``PR_SET_PDEATHSIG``;
    no thread, so nothing of it counts against the build's memory limit), and end at once if
    the parent is already gone."""
    import ctypes
    import signal

    libc = ctypes.CDLL(None, use_errno=True)
    pr_set_pdeathsig = 1
    if libc.prctl(pr_set_pdeathsig, signal.SIGKILL, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    if os.getppid() != parent_pid:  # it died before the request took effect
        os._exit(PARENT_GONE_EXIT)


def _out_of_address_space(exc: ImportError) -> bool:
    message = str(exc).lower()
    return "failed to map segment" in message or "cannot allocate memory" in message


def run(
    corpus_dir: Path, out: Path, *, memory_mb: int, cpu_s: int = 0, override_reason: str | None = None
) -> int:
    if memory_mb > 0:
        limit = memory_mb << 20
        resource.setrlimit(resource.RLIMIT_DATA, (limit, limit))
    if cpu_s > 0:
        # A backstop for a service killed with -9: its time limit dies with it, this one not.
        resource.setrlimit(resource.RLIMIT_CPU, (cpu_s, cpu_s))
    out.mkdir(parents=True, exist_ok=True)
    try:
        from encoder.corpus import CorpusError, load_image, read_corpus
        from encoder.modelling.speaker import BuildQualityError, BuildResourceError, build_speaker_model
        from proto.artifact import artifact_to_bytes
    except (MemoryError, ImportError, SystemError) as exc:
        # Under its memory limit a library's shared object can fail to load ("failed to map
        # segment"), and an allocation in C can fail without saying so ("SystemError: error
        # return without exception set", seen once in CI importing encoder.corpus): that is
        # the limit too. Any other import error is a broken install.
        if isinstance(exc, ImportError) and not (memory_mb > 0 and _out_of_address_space(exc)):
            raise
        if isinstance(exc, SystemError) and memory_mb <= 0:
            raise
        _write_result(out, BuildResult.failure("memory", memory_limit_message(memory_mb)))
        return 0

    def progress(stage: str, fraction: float) -> None:
        print(json.dumps({"stage": stage, "fraction": fraction}), flush=True)

    try:
        corpus = read_corpus(corpus_dir, check_images=False)
        predicted = predicted_peak_mb(
            n_images=len(corpus.visemes.image_paths),
            width=corpus.intrinsics.width,
            height=corpus.intrinsics.height,
        )
        if memory_mb > 0 and predicted > memory_mb:
            message = (
                f"the build would need about {predicted:.0f} MB ({len(corpus.visemes.image_paths)} images of "
                f"{corpus.intrinsics.width}x{corpus.intrinsics.height} decoded, plus the build's own "
                f"{BASELINE_MB} MB), more than its memory limit of {memory_mb} MB; nothing was built"
            )
            _write_result(out, BuildResult.failure("memory", message))
            return 0
        progress("decoding images", 0.01)
        images = [load_image(path) for path in corpus.visemes.image_paths]
        budget = None if memory_mb <= 0 else memory_mb - predicted
        model, report = build_speaker_model(
            corpus, images, progress=progress, memory_budget_mb=budget, override_reason=override_reason
        )
        data = artifact_to_bytes(model)
    except MemoryError:
        _write_result(out, BuildResult.failure("memory", memory_limit_message(memory_mb)))
        return 0
    except BuildResourceError as exc:
        _write_result(out, BuildResult.failure("memory", f"{exc}; nothing was built"))
        return 0
    except CorpusError as exc:
        # Name the corpus's files relative to it: the server's paths are nobody's business.
        message = str(exc).replace(f"{corpus_dir.resolve()}/", "").replace(f"{corpus_dir}/", "")
        _write_result(out, BuildResult.failure("corpus", message))
        return 0
    except BuildQualityError as exc:
        _write_result(
            out, BuildResult.failure("quality", f"quality check failed: {exc}", report=exc.report.to_dict())
        )
        return 0
    except Exception as exc:  # reported as an internal error; the traceback goes to the log
        if "memory" in str(exc).lower():  # OpenCV's allocation failures are cv2.error
            _write_result(out, BuildResult.failure("memory", memory_limit_message(memory_mb)))
            return 0
        traceback.print_exc(file=sys.stderr)
        _write_result(out, BuildResult.failure("internal", "internal error during the build"))
        return 0
    (out / "model.fcmodel.tmp").write_bytes(data)
    (out / "model.fcmodel.tmp").replace(out / "model.fcmodel")
    _write_result(out, BuildResult(succeeded=True, report=report.to_dict(), version_id=model.version_id))
    return 0


#: Measured: the build process of the demo corpus peaks at 241 MB (55 images of 640x480, 50 MB
#: of them decoded); the modules, the model and the appearance training take about this much.
BASELINE_MB = 190
#: Decoded images are held as uint8 RGB, with float32 copies of a few at a time in the checks.
IMAGE_COPIES = 1.2


def predicted_peak_mb(*, n_images: int, width: int, height: int) -> float:
    """The build's peak memory predicted before it starts (MB): the baseline plus the viseme
    images decoded (a build whose prediction exceeds its limit is refused at once)."""
    return BASELINE_MB + IMAGE_COPIES * n_images * width * height * 3 / 2**20


def memory_limit_message(memory_mb: int) -> str:
    """What a build that reached its memory limit says (the runner uses it too)."""
    return (
        f"the build reached its memory limit of {memory_mb} MB "
        "(a corpus this large or this odd cannot be built)"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m service.build_worker", description=__doc__)
    parser.add_argument("--corpus", type=Path, required=True, help="the validated corpus folder")
    parser.add_argument("--out", type=Path, required=True, help="where model.fcmodel and result.json go")
    parser.add_argument("--memory-mb", type=int, default=2048, help="memory limit (0: none)")
    parser.add_argument("--cpu-s", type=int, default=0, help="CPU-time limit, seconds (0: none)")
    parser.add_argument(
        "--override-reason", help="an administrator's reason to build despite the quality gate"
    )
    parser.add_argument(
        "--parent-pid",
        type=int,
        help="the service that started the build: the build ends when it dies, even by kill -9",
    )
    args = parser.parse_args(argv)
    if args.parent_pid is not None:
        _end_with_parent(args.parent_pid)
    return run(
        args.corpus,
        args.out,
        memory_mb=args.memory_mb,
        cpu_s=args.cpu_s,
        override_reason=args.override_reason,
    )


if __name__ == "__main__":
    sys.exit(main())
