"""Importers of other capture formats into the enrolment corpus format (``docs/enrolment-corpus.md``)."""
