"""The ``robotino-slam`` command line: one sub-command per job."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from server import evaluate, probe, recordings, replay, runner, sim_robot
from server.export import MAP_FORMATS


def _add_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="map live: the built-in simulated robot by default, or real hardware",
        description="Run the live application: devices -> pipeline -> REST API and viewer. "
        "With no device options it starts the simulated robot (sim-robot) and connects the "
        "real drivers to it.",
    )
    _add_application_options(p)
    p.add_argument(
        "--record",
        nargs="?",
        const="",
        metavar="PATH",
        help="record the whole session to PATH (default recordings/<date-time>.mcap)",
    )
    p.set_defaults(func=runner.main_run)


def _add_record(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "record",
        help="headless recording: no viewer, autonomous drive for S seconds, then stop",
        description="Start the application without a viewer, drive autonomously, record "
        "every event for --duration seconds, stop the robot, close the file and print it.",
    )
    _add_application_options(p)
    p.add_argument("--duration", type=float, required=True, metavar="S", help="seconds")
    p.add_argument("--out", type=Path, help="file (default recordings/<date-time>.mcap)")
    p.set_defaults(func=recordings.main_record)


def _add_replay(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay",
        help="feed a recording through the pipeline (exactly, or paced, or in the viewer)",
        description="Replay an MCAP recording with its recorded parameters (re-tune with "
        "--params) and print the final figures: scans, points, final pose and, for "
        "simulated recordings, the trajectory error against the truth.",
    )
    p.add_argument("file", type=Path, help="the .mcap recording")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0, help="times real time (default 1)")
    pace.add_argument("--fast", action="store_true", help="as fast as possible")
    p.add_argument("--viewer", action="store_true", help="watch it in the browser viewer")
    p.add_argument("--params", type=Path, help="TOML/JSON file of parameters to change")
    p.add_argument("--host", default="127.0.0.1", help="viewer address")
    p.add_argument("--viewer-port", type=int, default=8080, help="viewer port")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=replay.main_replay)


def _add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help="replay a recording fast and write its map (PLY, PCD, LAS or CSV)",
    )
    p.add_argument("file", type=Path, help="the .mcap recording")
    p.add_argument("--format", required=True, choices=MAP_FORMATS)
    p.add_argument("--out", type=Path, required=True, help="the map file to write")
    p.add_argument("--voxel", type=float, metavar="M", help="voxel down-sampling size [m]")
    p.add_argument("--params", type=Path, help="TOML/JSON file of parameters to change")
    p.set_defaults(func=replay.main_export)


def _add_application_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, help="TOML config file (see README)")
    p.add_argument("--robot", help="Robotino base URL, e.g. http://192.168.0.10")
    p.add_argument("--laser", help="Hokuyo serial port (e.g. /dev/ttyACM0) or 'rest'")
    p.add_argument("--northstar", help="NorthStar 2 serial port (e.g. /dev/ttyUSB0) or 'none'")
    p.add_argument("--robot-model", choices=["robotino2", "robotino3"])
    p.add_argument("--world", help="simulated world (fiee_corridor, loop_200m2 or a JSON file)")
    p.add_argument("--seed", type=int, help="simulation seed")
    p.add_argument("--host", help="address to serve on (default 127.0.0.1)")
    p.add_argument(
        "--token",
        help="operator token for control off loopback (default $ROBOTINO_SLAM_TOKEN, then the "
        "config's server.token; generated and printed when serving off loopback without one)",
    )
    p.add_argument("--api-port", type=int, help="REST API port (default 8000)")
    p.add_argument("--viewer-port", type=int, help="viewer port (default 8080)")
    p.add_argument("--headless", action="store_true", default=None, help="no viewer")


def _add_probe(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("probe", help="device diagnostics: talk to one device, print what it says")
    dev = p.add_subparsers(dest="device", required=True)
    laser = dev.add_parser("laser", help="a Hokuyo URG-04LX over SCIP 2.0")
    laser.add_argument("--port", required=True)
    robot = dev.add_parser("robot", help="a Robotino over its REST API (never moves it)")
    robot.add_argument("--url", required=True)
    ns = dev.add_parser("northstar", help="a NorthStar 2 detector")
    ns.add_argument("--port", required=True)
    ns.add_argument("--room", type=int, default=3, choices=[3, 4, 5])
    ns.add_argument("--ceiling-m", type=float, default=2.8)
    for q in (laser, robot, ns):
        q.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=probe.main_probe)


def _add_sim_robot(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim-robot",
        help="a simulated Robotino on its real protocols (REST, SCIP 2.0, NorthStar 2)",
        description="Start the protocol emulators on a simulated robot, print one JSON line "
        "with the REST URL and the two device paths, and run until stopped.",
    )
    sim_robot.add_arguments(p)
    p.set_defaults(func=sim_robot.run_sim_robot)


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="accuracy against the simulator's truth (trajectory, map, two-pass offset)",
        description="Run a simulated route in lockstep through the pipeline in each mode and "
        "score it against the true poses and surfaces.",
    )
    evaluate.add_arguments(p)
    p.set_defaults(func=evaluate.run_evaluate)


SUBCOMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [
    _add_run,
    _add_record,
    _add_replay,
    _add_export,
    _add_sim_robot,
    _add_probe,
    _add_evaluate,
]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every sub-command."""
    parser = argparse.ArgumentParser(
        prog="robotino-slam", description="Live 3D mapping for the Festo Robotino."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for add in SUBCOMMANDS:
        add(sub)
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
