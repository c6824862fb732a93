"""The ``robotino-slam`` command line: one sub-command per module of this package."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from server.app.cli import (
    calibrate,
    evaluate,
    export,
    import_bag,
    probe,
    record,
    replay,
    run,
    sim_robot,
)

#: The sub-commands, in the order ``--help`` lists them.
SUBCOMMANDS = (run, record, replay, export, import_bag, sim_robot, probe, evaluate, calibrate)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every sub-command."""
    parser = argparse.ArgumentParser(
        prog="robotino-slam", description="Live 3D mapping for the Festo Robotino."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for command in SUBCOMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``robotino-slam`` console script."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
