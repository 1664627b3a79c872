"""The zenoh flags, defined once (:mod:`transport.options`): every process has them under the same
names, the old names still work and warn, and a missing config file is named."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from transport.options import ZenohOptions, add_zenoh_arguments, zenoh_options

FLAGS = ("--zenoh-connect", "--zenoh-listen", "--zenoh-config")


def parsed(argv: list[str], **kwargs) -> ZenohOptions:
    parser = argparse.ArgumentParser(prog="facecodec-test")
    add_zenoh_arguments(parser, **kwargs)
    return zenoh_options(parser.parse_args(argv))


def test_the_flags_give_the_options(tmp_path: Path) -> None:
    config = tmp_path / "client.json5"
    config.write_text("{}")
    options = parsed(
        ["--zenoh-mode", "peer", "--zenoh-connect", "tcp/a:1", "--zenoh-connect", "tcp/b:2"]
        + ["--zenoh-listen", "tcp/c:3", "--zenoh-config", str(config)]
    )
    assert options == ZenohOptions(
        mode="peer", listen=("tcp/c:3",), connect=("tcp/a:1", "tcp/b:2"), config_file=config
    )
    assert parsed([]) == ZenohOptions(mode="client")


def test_the_old_names_still_work_and_warn(capsys: pytest.CaptureFixture[str]) -> None:
    old = parsed(
        ["--mode", "peer", "--connect", "tcp/a:1", "--zenoh-connect", "tcp/b:2", "--listen", "tcp/c:3"]
    )
    assert old == ZenohOptions(mode="peer", listen=("tcp/c:3",), connect=("tcp/a:1", "tcp/b:2"))
    err = capsys.readouterr().err
    assert "facecodec-test: warning: --mode is now --zenoh-mode" in err
    assert "--connect is now --zenoh-connect" in err and "--listen is now --zenoh-listen" in err
    assert err.count("warning") == 3  # the new name does not warn
    with pytest.raises(SystemExit):
        parsed(["--connect", "tcp/a:1"], old_names=False)


def test_a_router_has_no_mode_flag_and_listens_by_default(tmp_path: Path, capsys) -> None:
    parser = argparse.ArgumentParser(prog="router")
    add_zenoh_arguments(parser, modes=None, default_mode="router")
    args = parser.parse_args([])
    assert zenoh_options(args, default_listen=["tcp/127.0.0.1:7447"]).listen == ("tcp/127.0.0.1:7447",)
    config = tmp_path / "router.json5"
    config.write_text("{}")
    args = parser.parse_args(["-c", str(config)])  # as zenohd -c
    assert zenoh_options(args, default_listen=["tcp/127.0.0.1:7447"]) == ZenohOptions(
        mode="router", config_file=config
    )  # the file's endpoints
    assert "-c is now --zenoh-config" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parser.parse_args(["--zenoh-mode", "peer"])


def test_a_missing_config_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"--zenoh-config .*absent.json5: no such file"):
        parsed(["--zenoh-config", str(tmp_path / "absent.json5")])


@pytest.mark.parametrize(
    "command",
    [
        ["encoder.cli"],
        ["decoder.cli", "room"],
        ["decoder.cli", "play-fap"],
        ["service.cli"],
        ["transport.router"],
    ],
)
def test_every_process_takes_the_same_zenoh_flags(command: list[str]) -> None:
    shown = subprocess.run(
        [sys.executable, "-m", *command, "--help"], capture_output=True, text=True, timeout=60, check=True
    ).stdout
    assert all(flag in shown for flag in FLAGS), shown
    assert ("--zenoh-mode" in shown) == (command[0] != "transport.router")
