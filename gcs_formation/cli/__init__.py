"""``gcs-formation`` command line: one sub-module per sub-command.

Each module in ``SUBCOMMANDS`` exposes ``register(subparsers)`` which adds its parser and sets
``func`` (a callable taking the parsed ``argparse.Namespace`` and returning an exit status).
User errors (``GcsError``) print one line on stderr and exit with their status (2); nothing
prints a traceback for bad input.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import NoReturn

from gcs_formation import __version__
from gcs_formation.errors import GcsError

# Order is the order shown in --help.
SUBCOMMANDS = ["simulate", "fly", "run", "agent", "operator", "demo", "report", "replay"]


class _OneLineParser(argparse.ArgumentParser):
    """argparse without the usage dump on a bad flag: one line ``gcs-formation: error: ...``,
    exit status 2, like every other user error. Sub-command parsers inherit the class."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"gcs-formation: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _OneLineParser(
        prog="gcs-formation",
        description="Fly PX4 and ArduPilot multicopters in formation over MAVLink.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in SUBCOMMANDS:
        try:
            module = importlib.import_module(f"gcs_formation.cli.{name}")
        except ModuleNotFoundError as exc:
            # A sub-command still being built is simply absent; any other import error is a bug.
            if exc.name == f"gcs_formation.cli.{name}":
                continue
            raise
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status = args.func(args)
    except GcsError as exc:
        print(f"gcs-formation: error: {exc}", file=sys.stderr)
        return exc.exit_status
    except KeyboardInterrupt:
        print("gcs-formation: interrupted", file=sys.stderr)
        return 130
    return int(status or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
