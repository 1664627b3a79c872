"""The end-to-end tests' processes (:class:`tests.helpers.processes.Procs`), stopped at the end."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from tests.helpers.processes import Procs


@pytest.fixture
def procs(tmp_path) -> Iterator[Procs]:
    p = Procs(tmp_path)
    try:
        yield p
    finally:
        p.stop_all()
