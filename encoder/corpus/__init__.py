"""The enrolment corpus: its types, its one reader (with full validation), its writer and its
archives.

The format is specified in ``docs/enrolment-corpus.md``; this package is its one implementation.
Every consumer (the service, the experiments, the benchmarks) reads corpora only through
:func:`read_corpus`, and the demo generator writes them only through :class:`CorpusWriter`.

``types``
    :class:`EnrolmentCorpus`, :class:`VisemeSet`, :class:`CorpusSequence`, :class:`CorpusPoint`,
    :class:`CorpusError` and the format's limits (pure).
``reader``
    :func:`read_corpus`, :func:`load_image` (files, image decoding).
``writer``
    :class:`CorpusWriter` (an atomic folder writer).
``archive``
    :func:`unpack_corpus_archive` (bounded, safe unpacking of an upload) and
    :func:`pack_corpus_archive`.

The reader, writer and archives are I/O adapters; the numeric core never imports them.
"""

from encoder.corpus.archive import pack_corpus_archive, unpack_corpus_archive
from encoder.corpus.reader import load_image, read_corpus
from encoder.corpus.types import (
    FORMAT_NAME,
    FORMAT_VERSION,
    IMAGE_SUFFIXES,
    MIN_VISEMES,
    CorpusError,
    CorpusPoint,
    CorpusSequence,
    EnrolmentCorpus,
    MouthInteriorSection,
    VisemeSet,
)
from encoder.corpus.writer import CorpusWriter

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "IMAGE_SUFFIXES",
    "MIN_VISEMES",
    "CorpusError",
    "CorpusPoint",
    "CorpusSequence",
    "CorpusWriter",
    "EnrolmentCorpus",
    "MouthInteriorSection",
    "VisemeSet",
    "load_image",
    "pack_corpus_archive",
    "read_corpus",
    "unpack_corpus_archive",
]
