"""The systemd units of deploy/ pass ``systemd-analyze verify`` (issue 15, item 4), so none can
rot; skipped where systemd-analyze is not installed. The executables named by ``ExecStart`` are
not installed here: each is replaced by /bin/true for the check, the rest of the unit is as
shipped."""

import re
import shutil
import subprocess
from pathlib import Path

import pytest

UNITS = sorted((Path(__file__).parents[1] / "deploy" / "systemd").glob("*.service"))


def test_there_are_units_for_the_router_and_the_service():
    assert {u.name for u in UNITS} == {"facecodec-router.service", "facecodec-service.service"}


@pytest.mark.parametrize("unit", UNITS, ids=lambda u: u.name)
def test_unit_passes_systemd_analyze_verify(unit, tmp_path):
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze is not installed")
    text = unit.read_text()
    assert re.search(r"^ExecStart=/\S+", text, flags=re.MULTILINE)
    checked = tmp_path / unit.name
    checked.write_text(re.sub(r"^ExecStart=/\S+", "ExecStart=/bin/true", text, flags=re.MULTILINE))
    result = subprocess.run(["systemd-analyze", "verify", str(checked)], capture_output=True, text=True)
    assert result.returncode == 0 and not result.stderr.strip(), result.stderr


@pytest.mark.parametrize("unit", UNITS, ids=lambda u: u.name)
def test_unit_bounds_open_files_and_memory(unit):
    # Issue 25: neither unit had LimitNOFILE or a memory limit.
    text = unit.read_text()
    files = re.search(r"^LimitNOFILE=(\d+)$", text, flags=re.MULTILINE)
    assert files and int(files.group(1)) >= 4096, "LimitNOFILE must cover the connections it holds"
    assert re.search(r"^MemoryMax=\d+[KMG]$", text, flags=re.MULTILINE), "no MemoryMax"
