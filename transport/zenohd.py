"""The Rust zenoh router, ``zenohd``, pinned to the version of the Python package.

facecodec's routers are either ``facecodec-router`` (a Python process, ``transport/router.py``) or
``zenohd``; both take the same JSON5 config file with ``-c`` (``deploy/zenoh/``). ``make zenohd``
builds :data:`ZENOHD_VERSION` with cargo into ``.zenohd/bin/``; ``python -m transport.zenohd
--check [PATH]`` says whether a zenohd matches the installed ``eclipse-zenoh`` (same major and
minor version: the protocol and the config schema are those of a minor release).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
from importlib.metadata import version as package_version
from pathlib import Path

__all__ = ["ZENOHD_VERSION", "find_zenohd", "zenohd_version", "version_problem", "router_command"]

#: The zenohd release ``make zenohd`` builds (the Makefile's ZENOHD_VERSION; a test keeps them equal).
ZENOHD_VERSION = "1.10.2"
LOCAL_BUILD = Path(__file__).resolve().parents[1] / ".zenohd" / "bin" / "zenohd"


def find_zenohd() -> Path | None:
    """``$FACECODEC_ZENOHD``, else ``make zenohd``'s build, else ``zenohd`` on the PATH."""
    given = os.environ.get("FACECODEC_ZENOHD")
    if given:
        return Path(given)
    if LOCAL_BUILD.is_file():
        return LOCAL_BUILD
    found = shutil.which("zenohd")
    return None if found is None else Path(found)


def zenohd_version(path: Path) -> str:
    """The version ``path --version`` prints; ``ValueError`` when it prints none."""
    try:
        out = subprocess.run([str(path), "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise ValueError(f"{path}: cannot run it ({exc})") from None
    match = re.search(r"zenohd v(\d+\.\d+\.\d+)", out)
    if match is None:
        raise ValueError(f"{path} --version printed no zenohd version: {out[-200:]!r}")
    return match.group(1)


def version_problem(zenohd: str, python_package: str) -> str | None:
    """What is wrong when a zenohd of version ``zenohd`` routes for ``eclipse-zenoh``
    ``python_package`` (``None``: nothing)."""
    if zenohd.split(".")[:2] != python_package.split(".")[:2]:
        return (
            f"zenohd {zenohd} does not match eclipse-zenoh {python_package}: routers and clients must "
            f"share a minor release; build zenohd {ZENOHD_VERSION} with `make zenohd`"
        )
    return None


def router_command(kind: str, config_file: str | os.PathLike[str]) -> list[str]:
    """The command line of a router of ``kind`` (``python`` or ``zenohd``) with this config."""
    if kind == "python":
        return [sys.executable, "-m", "transport.router", "--zenoh-config", str(config_file)]
    if kind == "zenohd":
        path = find_zenohd()
        if path is None:
            raise FileNotFoundError("zenohd is not installed (make zenohd)")
        return [str(path), "-c", str(config_file)]
    raise ValueError(f"router kind must be python or zenohd, got {kind!r}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m transport.zenohd", description=__doc__.splitlines()[0])
    p.add_argument("--check", nargs="?", const="", metavar="PATH", help="check a zenohd (default: found one)")
    args = p.parse_args(argv)
    path = Path(args.check) if args.check else find_zenohd()
    if path is None:
        print("zenohd: not installed (make zenohd)", file=sys.stderr)
        return 1
    try:
        found = zenohd_version(path)
    except ValueError as exc:
        print(f"zenohd: {exc}", file=sys.stderr)
        return 1
    package = package_version("eclipse-zenoh")
    problem = version_problem(found, package)
    if problem is not None:
        print(f"zenohd: {problem}", file=sys.stderr)
        return 1
    note = "" if found == package else f" (patch releases differ; {ZENOHD_VERSION} is pinned)"
    print(f"zenohd {found} at {path} matches eclipse-zenoh {package}{note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
