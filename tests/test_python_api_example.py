"""docs/python-api.md's example, run as it is on a small generated corpus: it builds a model,
tracks, scores against ground truth and renders a delegate."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import cv2

DOC = Path(__file__).resolve().parents[1] / "docs" / "python-api.md"


def test_the_python_api_example_in_the_docs_runs(small_product_corpus, tmp_path):
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    assert len(blocks) == 1, "docs/python-api.md should hold one example"
    script = tmp_path / "example.py"
    script.write_text(blocks[0])
    out = subprocess.run(
        [sys.executable, str(script), str(small_product_corpus.root)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    match = re.search(r"(\d+) frames, RMS 3D error ([\d.]+) cm \(oracle floor ([\d.]+) cm\)", out.stdout)
    assert match, out.stdout
    frames, rms, floor = int(match[1]), float(match[2]), float(match[3])
    assert frames >= 10 and 0 < floor <= rms < 0.3, out.stdout
    assert (tmp_path / "demo-a.fcmodel").stat().st_size > 10_000
    delegate = cv2.imread(str(tmp_path / "delegate.png"))
    assert delegate is not None and delegate.std() > 10  # a face, not an empty tile
