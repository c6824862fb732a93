"""``robotino-slam calibrate``: the calibration routine, its estimate written to the config.

Drives :class:`server.core.calibration.CalibrationRoutine` (spin, sideways, forward along
and at an angle to the nearest wall) on the built-in simulated robot of ``--world`` /
``--seed`` / ``--profile`` at the world's start, prints the estimated odometry scale
factors and laser mount misalignment (and, beside one wall only, that the forward scale
may be low: :data:`ONE_WALL`), and with ``--config FILE`` writes them into FILE's
``[params.robot.odometry_scale]`` and ``[params.laser.mount]``, with ``[params.slam]
turn_scale_std`` and ``[params.smoother] distance_scale_std`` set to the calibrated priors
(:data:`server.core.calibration.CALIBRATED_TURN_SCALE_STD`,
:data:`server.core.calibration.CALIBRATED_DISTANCE_SCALE_STD`) (the file is created when
missing; its other settings and comments are kept; the result is checked by loading it
back, and the old file is left as it was when that fails).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import tomlkit

from drivers.sim.error_profile import PROFILES
from server.app.config import load_config
from server.core.calibration import CalibrationError
from server.core.params import Params
from server.sim.calibrate import calibrate_simulated

#: Printed after a calibration beside one wall (``heading_from_both_walls`` false).
ONE_WALL = (
    "note: one wall only, so the robot's heading while it drove was not measured: the "
    "odometry's own curvature can put the forward scale some 0.5 % low (0.3-0.9 % on the "
    "development spots); for the best result start the routine in a corridor, between two "
    "plain parallel walls"
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``calibrate``."""
    p = sub.add_parser(
        "calibrate",
        help="estimate the odometry scale factors and the laser mount; write them to a config",
        description="Drive the calibration routine (turn on the spot, sideways, forward along "
        "and at an angle to a wall) on the simulated robot and estimate the wheel odometry's "
        "scale factors and the laser mount's misalignment from the laser's ranges.",
    )
    p.add_argument("--config", type=Path, help="TOML config to write the result into")
    p.add_argument("--world", default=None, help="simulated world (default: the config's)")
    p.add_argument("--seed", type=int, default=None, help="simulated robot (default: config's)")
    p.add_argument("--profile", choices=PROFILES, default=None, help="the robot's error profile")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=main)


def write_calibration(path: Path, update: dict) -> None:
    """Merge the parameter update (``{"robot": ..., "laser": ..., "slam": ...,
    "smoother": ...}``) into the config's ``[params]`` tables, keeping everything else;
    ValueError (file untouched) when the result is not a valid config."""
    old = path.read_text() if path.exists() else None
    doc = tomlkit.parse(old) if old is not None else tomlkit.document()

    def merge(table, values: dict) -> None:
        for key, value in values.items():
            if isinstance(value, dict):
                if key not in table:
                    table[key] = tomlkit.table()
                merge(table[key], value)
            else:
                table[key] = round(float(value), 6)

    merge(doc, {"params": update})
    path.write_text(tomlkit.dumps(doc))
    try:
        load_config(path)
    except ValueError:
        if old is None:
            path.unlink()
        else:
            path.write_text(old)
        raise


def main(args: argparse.Namespace) -> int:
    """Run the routine, print the estimate, write it; 2 on bad input, 1 if it failed."""
    try:
        config = load_config(args.config if args.config and args.config.exists() else None)
    except ValueError as exc:
        print(f"robotino-slam calibrate: {exc}", file=sys.stderr)
        return 2
    world = args.world or config.sim.world
    seed = config.sim.seed if args.seed is None else args.seed
    profile = args.profile or config.sim.profile
    try:
        result = calibrate_simulated(world, seed, profile, Params())
    except CalibrationError as exc:
        print(f"robotino-slam calibrate: the routine failed: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:  # WorldError, ProfileError
        print(f"robotino-slam calibrate: {exc}", file=sys.stderr)
        return 2
    cal = result.calibration
    update = cal.params_update(config.params.laser.mount)
    if args.config is not None:
        try:
            write_calibration(args.config, update)
        except (OSError, ValueError) as exc:
            print(f"robotino-slam calibrate: cannot write {args.config}: {exc}", file=sys.stderr)
            return 2
    out = {
        "world": world,
        "seed": seed,
        "profile": profile,
        "estimate": cal.describe(),
        "params": update,
        "written_to": str(args.config) if args.config else None,
        "duration_s": round(result.duration_s, 1),
    }
    if args.json:
        print(json.dumps(out))
    else:
        e = out["estimate"]
        print(
            f"odometry over-reports: forward {e['forward_scale_pct']:+.2f} % "
            f"(standard error {e['forward_scale_se_pct']:.2f} %), sideways "
            f"{e['lateral_scale_pct']:+.2f} %, rotation {e['rotation_scale_pct']:+.2f} %"
        )
        r, p, y = e["mount_delta_rpy_deg"]
        print(f"laser mount misaligned: roll {r:+.2f} deg, pitch {p:+.2f} deg, yaw {y:+.2f} deg")
        if e["moved_on_m"]:
            print(
                f"note: no plain stretch of wall in sight at the start; the robot drove "
                f"{abs(e['moved_on_m']):.1f} m along the wall and calibrated there"
            )
        if not e["heading_from_both_walls"]:
            print(ONE_WALL)
        print(f"written to {args.config}" if args.config else "not written (no --config)")
    return 0
