"""The command line: parsing and wiring only; each subcommand's work lives in its module."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from companiond import __version__

Handler = Callable[[argparse.Namespace], int]


def setup_logging(verbose: int) -> None:
    """Log to stderr, readable on a terminal and in journald (which adds its own time)."""
    level = logging.DEBUG if verbose > 0 else logging.INFO
    fmt = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"
    if not sys.stderr.isatty() and _under_journald():
        fmt = "%(levelname)s %(name)s: %(message)s"
    logging.basicConfig(level=level, format=fmt, stream=sys.stderr, force=True)


def _under_journald() -> bool:
    import os

    return "JOURNAL_STREAM" in os.environ


def _cmd_config_check(args: argparse.Namespace) -> int:
    from companiond.config import ConfigError, load_settings

    try:
        settings = load_settings(args.file)
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return 2
    print(
        f"{args.file}: OK ({len(settings.sensors)} sensor port(s), control {settings.control.mode})"
    )
    return 0


def _add_config(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("config", help="work with configuration files")
    csub = p.add_subparsers(dest="config_cmd", required=True)
    check = csub.add_parser("check", help="validate a config file and its env overrides")
    check.add_argument("file", type=Path)
    check.set_defaults(handler=_cmd_config_check)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="companiond",
        description="Companion-computer daemon that corrects a small boat's path for wind "
        "and current.",
    )
    parser.add_argument("--version", action="version", version=f"companiond {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_config(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `companiond` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    handler: Handler = args.handler
    try:
        return handler(args)
    except KeyboardInterrupt:
        return 130
