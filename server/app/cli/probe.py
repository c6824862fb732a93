"""``robotino-slam probe laser|robot|northstar``: talk to one device and print what it says.

Exit status 0 with the device's answer (a readable listing, or one JSON object with
``--json``), or 2 with one line on stderr naming the device and what was tried when it
does not answer within 3 s.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from drivers.hokuyo import HokuyoError, probe_laser
from drivers.northstar import NorthStarError, probe_northstar
from drivers.robotino_rest import RobotinoError, probe_robot

TIMEOUT_S = 3.0


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``probe``."""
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
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run one probe; see the module docstring."""
    try:
        if args.device == "laser":
            result = probe_laser(args.port, timeout_s=TIMEOUT_S)
        elif args.device == "robot":
            result = probe_robot(args.url, timeout_s=TIMEOUT_S)
        else:
            result = probe_northstar(
                args.port, room=args.room, ceiling_m=args.ceiling_m, timeout_s=TIMEOUT_S
            )
    except (HokuyoError, NorthStarError, RobotinoError) as exc:
        print(f"robotino-slam probe {args.device}: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
    else:
        print(_listing(result))
    return 0


def _listing(result: dict[str, Any], indent: str = "") -> str:
    lines = []
    for key, value in result.items():
        if isinstance(value, dict):
            lines.append(f"{indent}{key}:")
            lines.append(_listing(value, indent + "  "))
        elif isinstance(value, list) and len(value) > 12:
            shown = ", ".join("-" if v is None else f"{v:.3f}" for v in value[:6])
            lines.append(f"{indent}{key}: [{shown}, ...] ({len(value)} values)")
        else:
            lines.append(f"{indent}{key}: {value}")
    return "\n".join(lines)
