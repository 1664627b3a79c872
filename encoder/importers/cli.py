"""``facecodec-import``: turn another capture format into an enrolment corpus.

Examples::

    facecodec-import holdout OUT/seed-100 data/outside-100/corpus
    facecodec-import holdout OUT/seed-100 data/outside-100-coarse/corpus --drop-rows

Formats: ``holdout`` (the hold-out generator's speaker folder: ``mesh.npz``, ``enrolment/``,
``sequence/``; :mod:`encoder.importers.holdout`). The corpus is written atomically and validated
with the corpus reader; the command prints its folder.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from encoder.corpus import CorpusError
from encoder.importers.holdout import import_holdout_speaker
from transport.options import add_version_argument, plain


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="facecodec-import", description=plain(__doc__.splitlines()[0]))
    add_version_argument(p)
    p.add_argument("format", choices=("holdout",), help="the source format")
    p.add_argument("source", type=Path, help="the speaker folder to import")
    p.add_argument("destination", type=Path, help="the corpus folder to create (must not exist)")
    p.add_argument("--speaker-id", help="the corpus's speaker id (default: the source folder's name)")
    p.add_argument(
        "--sequence-name", default="conversation", help="name of the imported sequence (default conversation)"
    )
    p.add_argument(
        "--drop-rows", action="store_true", help="a coarser topology: every second grid row dropped"
    )
    args = p.parse_args(argv)
    try:
        corpus = import_holdout_speaker(
            args.source,
            args.destination,
            speaker_id=args.speaker_id,
            sequence_name=args.sequence_name,
            drop_rows=args.drop_rows,
        )
    except (CorpusError, FileExistsError) as exc:
        print(f"facecodec-import: {exc}", file=sys.stderr)
        return 2
    print(corpus.root)
    return 0


if __name__ == "__main__":
    sys.exit(main())
