"""The shape the code keeps: no function of ``decoder/``, ``encoder/``, ``service/`` or ``launch/`` over 80
lines (the compiled kernel excepted), and the ones still over it only ever shrinking."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_LINES = 80
#: The compiled kernel: one loop over the points, kept whole for numba.
EXCEPTED = {("encoder/tracking/kernels.py", "local_appearance_residuals")}
#: Functions still longer than MAX_LINES, at most as long as this, being split: lower a figure
#: when its function shrinks, remove it when the function is under the limit.
STILL_LONG: dict[tuple[str, str], int] = {}


def function_lengths() -> dict[tuple[str, str], int]:
    out: dict[tuple[str, str], int] = {}
    for package in ("decoder", "encoder", "service", "launch"):
        for path in sorted((ROOT / package).rglob("*.py")):
            tree = ast.parse(path.read_text(encoding="utf-8"))
            for node in ast.walk(tree):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    key = (path.relative_to(ROOT).as_posix(), node.name)
                    length = (node.end_lineno or node.lineno) - node.lineno + 1
                    out[key] = max(out.get(key, 0), length)
    return out


def test_no_function_grows_past_80_lines() -> None:
    lengths = function_lengths()
    too_long = {
        key: n
        for key, n in lengths.items()
        if n > MAX_LINES and key not in EXCEPTED and n > STILL_LONG.get(key, MAX_LINES)
    }
    assert not too_long, f"functions over {MAX_LINES} lines (split them): {too_long}"
    # The list of long ones only shrinks: an entry whose function got shorter is lowered.
    stale = {key: (limit, lengths.get(key)) for key, limit in STILL_LONG.items() if lengths.get(key) != limit}
    assert not stale, f"STILL_LONG is out of date (limit, now): {stale}"
