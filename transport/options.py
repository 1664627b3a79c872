"""The zenoh command-line flags of every facecodec process, defined once.

``facecodec-encoder``, ``facecodec-decoder`` (``room`` and ``play-fap``), ``facecodec-service``
and ``facecodec-router`` all take

``--zenoh-mode``
    ``client`` or ``peer`` (the service also ``router``; the router has none: it is one).
``--zenoh-connect ENDPOINT``, ``--zenoh-listen ENDPOINT``
    Explicit endpoints, repeatable (no scouting: :mod:`transport.config`).
``--zenoh-config FILE``
    A zenoh JSON5 config as the base (credentials, TLS: ``docs/meeting.md``).

The names the encoder, the decoder and the router had before (``--mode``, ``--connect``,
``--listen``; the router's ``-c``/``--config``) still work and warn on stderr.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from transport.config import zenoh_config

__all__ = ["ZenohOptions", "add_zenoh_arguments", "zenoh_options"]


@dataclass(frozen=True, slots=True)
class ZenohOptions:
    """Where a process's zenoh session connects or listens (explicit endpoints only).

    Attributes
    ----------
    mode
        ``"client"``, ``"peer"`` or ``"router"``.
    listen, connect
        Endpoints (``tcp/127.0.0.1:7447``, ``tls/host:7447``, ...).
    config_file
        A zenoh JSON5 config as the base, or ``None``.
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: Path | None = None

    def config(self, *, extra: Mapping[str, Any] | None = None) -> Any:
        """The ``zenoh.Config`` (:func:`transport.config.zenoh_config`).

        Raises
        ------
        ValueError
            An unknown mode, or a config file zenoh cannot read (named).
        """
        return zenoh_config(
            mode=self.mode,
            listen=self.listen,
            connect=self.connect,
            extra=extra,
            config_file=self.config_file,
        )


class _Renamed(argparse.Action):
    """An option whose old name still works and says, on stderr, what it is called now."""

    def __init__(self, option_strings: Sequence[str], dest: str, *, append: bool, **kwargs: Any) -> None:
        self.append = append
        super().__init__(option_strings, dest, **kwargs)

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        if option_string is not None and option_string != self.option_strings[0]:
            print(
                f"{parser.prog}: warning: {option_string} is now {self.option_strings[0]} "
                "(the old name still works)",
                file=sys.stderr,
            )
        if self.append:
            values = [*(getattr(namespace, self.dest, None) or []), values]
        setattr(namespace, self.dest, values)


def add_zenoh_arguments(
    parser: argparse.ArgumentParser,
    *,
    modes: Sequence[str] | None = ("client", "peer"),
    default_mode: str = "client",
    old_names: bool = True,
    listen_help: str = "zenoh endpoint to listen on (repeatable)",
    connect_help: str = "zenoh endpoint to connect to (repeatable)",
) -> None:
    """Add the zenoh flags to ``parser`` (read them back with :func:`zenoh_options`).

    Parameters
    ----------
    modes
        The modes ``--zenoh-mode`` accepts, or ``None`` for a process without the flag (a
        router); its mode is then ``default_mode``.
    default_mode
        The mode without ``--zenoh-mode``.
    old_names
        Also accept the names the process had before (``--mode``, ``--connect``, ``--listen``,
        and ``-c``/``--config`` for the router), with a warning.
    """
    group = parser.add_argument_group("zenoh")

    def names(new: str, *old: str) -> list[str]:
        return [new, *old] if old_names else [new]

    if modes is not None:
        group.add_argument(
            *names("--zenoh-mode", "--mode"),
            dest="zenoh_mode",
            action=_Renamed,
            append=False,
            choices=tuple(modes),
            default=default_mode,
            help=f"zenoh mode (default {default_mode})",
        )
    else:
        parser.set_defaults(zenoh_mode=default_mode)
    group.add_argument(
        *names("--zenoh-connect", "--connect"),
        dest="zenoh_connect",
        action=_Renamed,
        append=True,
        default=[],
        metavar="ENDPOINT",
        help=connect_help,
    )
    group.add_argument(
        *names("--zenoh-listen", "--listen"),
        dest="zenoh_listen",
        action=_Renamed,
        append=True,
        default=[],
        metavar="ENDPOINT",
        help=listen_help,
    )
    config_old = ("-c", "--config") if modes is None else ()
    group.add_argument(
        *names("--zenoh-config", *config_old),
        dest="zenoh_config",
        action=_Renamed,
        append=False,
        type=Path,
        default=None,
        metavar="FILE",
        help="a zenoh JSON5 config as the base (credentials, TLS: docs/meeting.md)",
    )


def zenoh_options(args: argparse.Namespace, *, default_listen: Sequence[str] = ()) -> ZenohOptions:
    """The :class:`ZenohOptions` of parsed arguments (:func:`add_zenoh_arguments`).

    ``default_listen`` applies when neither ``--zenoh-listen`` nor ``--zenoh-config`` is given.

    Raises
    ------
    ValueError
        ``--zenoh-config`` names no file.
    """
    config_file: Path | None = args.zenoh_config
    if config_file is not None and not config_file.is_file():
        raise ValueError(f"--zenoh-config {config_file}: no such file")
    listen = tuple(args.zenoh_listen) or (() if config_file is not None else tuple(default_listen))
    return ZenohOptions(
        mode=args.zenoh_mode, listen=listen, connect=tuple(args.zenoh_connect), config_file=config_file
    )


def add_version_argument(parser: argparse.ArgumentParser) -> None:
    """``--version``: the installed facecodec's version (every command has it)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        installed = version("facecodec")
    except PackageNotFoundError:  # run from a source tree that is not installed
        installed = "unknown (not installed)"
    parser.add_argument("--version", action="version", version=f"%(prog)s (facecodec) {installed}")


def plain(text: str) -> str:
    """``text`` (a docstring's words) without its reST markup, for ``--help``: ````x```` and
    ``:role:`x``` become ``x``."""
    import re

    text = re.sub(r":[a-z]+:`~?([^`]+)`", r"\1", text)
    return text.replace("``", "")
