"""``robotino-slam record --duration S [--out PATH]``: headless recording."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from drivers.lifeline import exit_now
from server.app.cli.options import add_application_options
from server.app.recordings import record_session
from server.app.runner import (
    SHUTDOWN_S,
    RunError,
    close_within,
    config_from_args,
    start_application,
)
from server.io.recording import RecordingError


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``record``."""
    p = sub.add_parser(
        "record",
        help="headless recording: no viewer, autonomous drive for S seconds, then stop",
        description="Start the application without a viewer, drive autonomously, record "
        "every event for --duration seconds, stop the robot, close the file and print it.",
    )
    add_application_options(p)
    p.add_argument("--duration", type=float, required=True, metavar="S", help="seconds")
    p.add_argument("--out", type=Path, help="file (default recordings/<date-time>.mcap)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """``robotino-slam record --duration S [--out PATH]``: headless recording."""
    try:
        config = config_from_args(args)
    except ValueError as exc:
        print(f"robotino-slam record: {exc}", file=sys.stderr)
        return 2
    config = config.model_copy(
        update={"server": config.server.model_copy(update={"headless": True})}
    )
    try:
        app = start_application(config)
    except RunError as exc:
        print(f"robotino-slam record: {exc}", file=sys.stderr)
        return 1
    # SIGTERM ends the recording early and cleanly, as Ctrl-C does
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        info = record_session(app.session, app.recordings, args.duration, args.out)
    except (ValueError, RecordingError) as exc:
        print(f"robotino-slam record: {exc}", file=sys.stderr)
        return 2
    finally:
        close_within(app, SHUTDOWN_S)
    print(f"{info.get('path', '')}: {info.get('events', 0)} events, {info.get('bytes', 0)} bytes")
    topics = ", ".join(f"{k} {v}" for k, v in sorted(info.get("by_topic", {}).items()))
    print(f"  {topics}; {info.get('chunks', 0)} chunks, {info.get('dropped', 0)} dropped")
    exit_now(0)
