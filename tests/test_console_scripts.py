"""Every console script a user is told about starts: ``--help`` exits 0 and prints its usage;
``--version`` prints the installed version."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"])


@pytest.mark.parametrize("script", SCRIPTS)
def test_console_script_starts_with_help(script):
    path = Path(sys.executable).parent / script
    if not path.exists():
        pytest.skip(f"{script} is not installed in this environment ({path}); run make test")
    out = subprocess.run([str(path), "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "usage:" in out.stdout and script in out.stdout


@pytest.mark.parametrize("script", SCRIPTS)
def test_console_script_says_its_version(script):
    path = Path(sys.executable).parent / script
    if not path.exists():
        pytest.skip(f"{script} is not installed in this environment ({path}); run make test")
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    out = subprocess.run([str(path), "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == f"{script} (facecodec) {version}"


class _Captured(Exception):
    """Raised instead of parsing: the parser a command built is in ``parser``."""

    def __init__(self, parser: object) -> None:
        self.parser = parser


def _parsers(parser):
    """``parser`` and every subcommand's parser."""
    import argparse

    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _parsers(sub)


def _undocumented(parser) -> list[str]:
    import argparse

    problems = []
    for p in _parsers(parser):
        for action in p._actions:
            if isinstance(
                action, (argparse._HelpAction, argparse._VersionAction, argparse._SubParsersAction)
            ):
                continue
            name = "/".join(action.option_strings) or action.dest
            text = action.help or ""
            if text == argparse.SUPPRESS:
                continue  # old names kept for a while, hidden on purpose
            if not text.strip():
                problems.append(f"{p.prog} {name}: no help")
            default = action.default
            shown = "default" in text.lower() or "%(default)" in text
            if action.option_strings and default not in (None, False, [], argparse.SUPPRESS) and not shown:
                problems.append(f"{p.prog} {name}: default {default!r} not in its help")
    return problems


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_option_has_help_and_says_its_default(script, monkeypatch):
    """The parser each command builds, taken at its parse_args: every argument has a help text,
    and every option with a default says it."""
    import argparse
    import importlib

    target = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"][script]
    module, _, function = target.partition(":")

    def capture(self, *args, **kwargs):
        raise _Captured(self)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", capture)
    monkeypatch.setattr(argparse.ArgumentParser, "parse_known_args", capture)
    with pytest.raises(_Captured) as caught:
        getattr(importlib.import_module(module), function)([])
    assert not _undocumented(caught.value.parser)
