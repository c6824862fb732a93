"""Command-line options shared by the sub-commands that start the application."""

from __future__ import annotations

import argparse
from pathlib import Path

from drivers.sim.error_profile import PROFILES


def add_application_options(p: argparse.ArgumentParser) -> None:
    """The device, simulation and server options that ``run`` and ``record`` share."""
    p.add_argument("--config", type=Path, help="TOML config file (see README)")
    p.add_argument("--robot", help="Robotino base URL, e.g. http://192.168.0.10")
    p.add_argument("--laser", help="Hokuyo serial port (e.g. /dev/ttyACM0) or 'rest'")
    p.add_argument("--northstar", help="NorthStar 2 serial port (e.g. /dev/ttyUSB0) or 'none'")
    p.add_argument("--robot-model", choices=["robotino2", "robotino3"])
    p.add_argument(
        "--world", help="simulated world (fiee_corridor, loop_200m2, dead_end or a JSON file)"
    )
    p.add_argument("--seed", type=int, help="simulation seed")
    p.add_argument(
        "--profile",
        choices=PROFILES,
        help="the simulated robot's error profile (default seed; see drivers/sim/error_profile)",
    )
    p.add_argument("--host", help="address to serve on (default 127.0.0.1)")
    p.add_argument(
        "--token",
        help="operator token for control off loopback; visible to other local users in the "
        "process list, prefer --token-file or $ROBOTINO_SLAM_TOKEN (then the config's "
        "server.token or server.token_file; generated and printed off loopback without one)",
    )
    p.add_argument(
        "--token-file",
        type=Path,
        metavar="PATH",
        help="read the operator token from PATH (its first line; the file must be readable "
        "by its owner only, chmod 600)",
    )
    p.add_argument("--api-port", type=int, help="REST API port (default 8000)")
    p.add_argument("--viewer-port", type=int, help="viewer port (default 8080)")
    p.add_argument("--headless", action="store_true", default=None, help="no viewer")
