"""``robotino-slam evaluate --world W --route R --seed S --mode M [--json]``."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from drivers.sim.error_profile import PROFILES
from server.sim.evaluate import (
    MODE_SETS,
    PIPELINE_MODES,
    ROUTES,
    SMOOTHED_MODES,
    evaluate,
    format_table,
    json_safe,
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``evaluate``."""
    p = sub.add_parser(
        "evaluate",
        help="accuracy against the simulator's truth (trajectory, map, two-pass offset)",
        description="Run a simulated route in lockstep through the pipeline in each mode and "
        "score it against the true poses and surfaces.",
    )
    add_arguments(p)
    p.set_defaults(func=main)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The evaluate command's options, for the CLI's ``evaluate`` sub-parser."""
    parser.add_argument("--world", default="fiee_corridor", help="world name or JSON path")
    parser.add_argument("--route", default="two-pass", choices=ROUTES)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--mode", default="all", choices=[*PIPELINE_MODES, *MODE_SETS])
    parser.add_argument("--json", action="store_true", help="print the JSON contract")
    parser.add_argument("--noise-free", action="store_true", help="ideal sensors (figures ~0)")
    parser.add_argument("--duration", type=float, default=None, help="autonomous run [s]")
    parser.add_argument(
        "--profile",
        default="seed",
        choices=PROFILES,
        help="the simulated robot's errors: seed (the original system's calibration) or realistic "
        "(percent odometry scale errors, slip, mount misalignment, uneven floor)",
    )
    parser.add_argument(
        "--calibrate",
        action="store_true",
        help="first drive the calibration routine on the same simulated robot, then the "
        "route with its result (odometry scale factors and laser mount)",
    )
    parser.add_argument(
        "--laps",
        type=_laps,
        default=1,
        help="route loop only: drive it this many times round, scoring the loop closure "
        "after each lap (loop_closure_per_lap_m)",
    )
    parser.add_argument(
        "--no-smoother",
        action="store_true",
        help="leave the smoother out (by default it runs beside slam and adds 'smoothed' "
        "figures; it takes about as long as the filter)",
    )


def _laps(text: str) -> int:
    """A lap count: an integer >= 1."""
    try:
        laps = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"laps must be an integer, got {text!r}") from None
    if laps < 1:
        raise argparse.ArgumentTypeError(f"laps must be >= 1, got {laps}")
    return laps


def main(args: argparse.Namespace) -> int:
    """Run the evaluation the parsed ``args`` ask for and print it; 2 on bad input."""
    try:
        result = evaluate(
            args.world,
            args.route,
            args.seed,
            args.mode,
            noise_free=args.noise_free,
            duration_s=args.duration,
            profile=args.profile,
            calibrate=args.calibrate,
            smoothed_modes=() if args.no_smoother else SMOOTHED_MODES,
            laps=args.laps,
        )
    except ValueError as exc:  # WorldError, SimulationError, EvaluationError, CalibrationError
        print(f"robotino-slam evaluate: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(json_safe(result), indent=2) if args.json else format_table(result))
    return 0


def main_argv(argv: Sequence[str] | None = None) -> int:
    """``robotino-slam evaluate --world W --route R --seed S --mode M [--json]``."""
    parser = argparse.ArgumentParser(
        prog="robotino-slam evaluate", description="Accuracy against the simulator's truth."
    )
    add_arguments(parser)
    return main(parser.parse_args(argv))
