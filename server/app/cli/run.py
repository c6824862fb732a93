"""``robotino-slam run``: devices -> session -> REST API (and viewer), until Ctrl-C.

Ctrl-C or SIGTERM, in any state, ends it within :data:`server.app.runner.SHUTDOWN_S`
(zero velocity first); a second one ends it at once.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path

from drivers.lifeline import STOP_SIGNALS, exit_now, stop_pipe
from server.app.cli.options import add_application_options
from server.app.foxglove_live import DEFAULT_PORT
from server.app.recordings import recording_path
from server.app.runner import (
    SHUTDOWN_S,
    RunError,
    close_within,
    config_from_args,
    start_application,
)
from server.io.recording import RecordingError


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``run``."""
    p = sub.add_parser(
        "run",
        help="map live: the built-in simulated robot by default, or real hardware",
        description="Run the live application: devices -> pipeline -> REST API and viewer. "
        "With no device options it starts the simulated robot (sim-robot) and connects the "
        "real drivers to it.",
    )
    add_application_options(p)
    p.add_argument(
        "--record",
        nargs="?",
        const="",
        metavar="PATH",
        help="record the whole session to PATH (default recordings/<date-time>.mcap)",
    )
    p.add_argument(
        "--foxglove",
        nargs="?",
        type=int,
        const=DEFAULT_PORT,
        metavar="PORT",
        help="also serve live data to Foxglove (WebSocket protocol) on PORT "
        f"(default {DEFAULT_PORT})",
    )
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """``robotino-slam run``."""
    try:
        config = config_from_args(args)
    except ValueError as exc:
        print(f"robotino-slam run: {exc}", file=sys.stderr)
        return 2
    record = None
    if getattr(args, "record", None) is not None:
        record = Path(args.record) if args.record else recording_path(config.recordings_dir, None)
    try:
        app = start_application(config, record, getattr(args, "foxglove", None))
    except (RunError, RecordingError) as exc:
        print(f"robotino-slam run: {exc}", file=sys.stderr)
        return 1
    wake, _ = stop_pipe()

    def stop_now(*_: object) -> None:
        # a second Ctrl-C or SIGTERM: no more waiting (no lock taken: os.write, not print)
        os.write(sys.stdout.fileno(), b"stopping now\n")
        if app.sim is not None:
            app.sim.proc.kill()
        os._exit(1)

    s = config.server
    print(f"REST API:  {app.api_url}  (docs: {app.api_url}/docs)", flush=True)
    if app.guard.generated:
        print(f"Operator token (control needs it): {app.guard.token}", flush=True)
    elif app.guard.required:
        print("Operator token: as configured (control needs it)", flush=True)
    else:
        print("Control: open on loopback (no operator token configured)", flush=True)
    if app.viewer is not None:
        print(f"Viewer:    http://{s.host}:{s.viewer_port}", flush=True)
    where = f"simulated robot in {config.sim.world}" if app.sim else config.devices.robot
    print(f"Robot:     {where}. Ctrl-C stops (the robot first).", flush=True)
    if record is not None:
        print(f"Recording: {record}", flush=True)
    if app.foxglove is not None:
        print(f"Foxglove:  ws://{s.host}:{app.foxglove.port}", flush=True)
    try:
        os.read(wake, 1)  # the first stop signal (drivers.lifeline.stop_pipe)
    finally:
        for sig in STOP_SIGNALS:
            signal.signal(sig, stop_now)
        print("stopping: zero velocity to the robot, then the devices, the servers", flush=True)
        close_within(app, SHUTDOWN_S)
    exit_now(0)
