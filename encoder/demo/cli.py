"""``facecodec-demo-speaker``: write a demo speaker's enrolment corpus (``docs/enrolment-corpus.md``).

Examples::

    facecodec-demo-speaker demo-a --data data          # the meeting's bead-free demo speaker
    facecodec-demo-speaker test-5201 --data data       # a test speaker of the family
    facecodec-demo-speaker --list

Names: ``demo-a``, ``demo-b``, ``paper-a`` (the paper's beaded speaker), ``dev-<seed>`` and
``test-<seed>`` (see :mod:`encoder.demo.generate`). The corpus goes to ``DATA/<name>/corpus``
and is reused when it is up to date.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from encoder.demo.generate import DEMO_SPEAKERS, FAMILY_DEV_SEEDS, FAMILY_TEST_SEEDS, ensure_demo_corpus
from transport.options import add_version_argument, plain


def _names() -> list[str]:
    return [
        *DEMO_SPEAKERS,
        *(f"dev-{s}" for s in FAMILY_DEV_SEEDS),
        *(f"test-{s}" for s in FAMILY_TEST_SEEDS),
    ]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="facecodec-demo-speaker", description=plain(__doc__.splitlines()[0]))
    add_version_argument(p)
    p.add_argument("name", nargs="?", help="demo-a, demo-b, paper-a, dev-<seed> or test-<seed>")
    p.add_argument("--data", type=Path, default=Path("data"), help="folder of the corpora (default data)")
    p.add_argument("--list", action="store_true", help="list the demo speakers")
    args = p.parse_args(argv)
    if args.list or args.name is None:
        print("\n".join(_names()))
        return 0 if args.list else 2
    try:
        corpus = ensure_demo_corpus(args.data, args.name)
    except ValueError as exc:
        print(f"facecodec-demo-speaker: {exc}", file=sys.stderr)
        return 2
    print(corpus.root)
    return 0


if __name__ == "__main__":
    sys.exit(main())
