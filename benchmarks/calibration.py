"""What the calibration routine gets right, summarised as one JSON object.

Runs :func:`server.sim.calibrate.calibrate_simulated` on the random worlds ``--worlds``
(default the development set, drivers/sim/random_world.DEVELOPMENT_WORLDS; robot seed =
world number) with profile ``--profile`` (``realistic``) and prints

- ``calibrated`` / ``worlds``: how many start spots the routine accepted;
- ``refused``: per refused world the routine's message;
- per figure (``forward_scale_pct``, ``lateral_scale_pct``, ``rotation_scale_pct``
  [percent points], ``mount_roll_deg``, ``mount_pitch_deg``, ``mount_yaw_deg``) the
  median and worst absolute error, estimate minus the drawn truth, over the worlds that
  calibrate, and of the standard error the routine reports for the forward scale
  (``forward_scale_se_pct``);
- ``per_world`` (with ``--per-world``): each world's errors;
- ``cpu_s``: the process CPU time the routines took.

Progress goes to stderr. Usage::

    python benchmarks/calibration.py [--worlds 1000-1019] [--profile realistic] [--per-world]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

from drivers.sim.random_world import DEVELOPMENT_WORLDS
from server.core.calibration import CalibrationError
from server.sim.calibrate import calibrate_simulated

FIGURES = (
    "forward_scale_pct",
    "lateral_scale_pct",
    "rotation_scale_pct",
    "mount_roll_deg",
    "mount_pitch_deg",
    "mount_yaw_deg",
)


def _span(text: str) -> list[int]:
    a, _, b = text.partition("-")
    return list(range(int(a), int(b or a) + 1))


def _flat(errors: dict) -> dict[str, float]:
    roll, pitch, yaw = errors["mount_rpy_deg"]
    out = {k: errors[k] for k in FIGURES[:3]}
    out.update(mount_roll_deg=roll, mount_pitch_deg=pitch, mount_yaw_deg=yaw)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", default=f"{DEVELOPMENT_WORLDS[0]}-{DEVELOPMENT_WORLDS[-1]}")
    ap.add_argument("--profile", default="realistic")
    ap.add_argument("--per-world", action="store_true")
    args = ap.parse_args()
    worlds = _span(args.worlds)
    per_world: dict[str, dict] = {}
    refused: dict[str, str] = {}
    cpu0 = time.process_time()
    for n in worlds:
        try:
            run = calibrate_simulated(f"random:{n}", n, args.profile)
            errors = _flat(run.errors())
            errors["forward_scale_se_pct"] = run.calibration.describe()["forward_scale_se_pct"]
        except CalibrationError as exc:
            refused[str(n)] = str(exc)
            print(f"random:{n}: refused: {exc}", file=sys.stderr, flush=True)
            continue
        per_world[str(n)] = errors
        print(f"random:{n}: {errors}", file=sys.stderr, flush=True)
    summary = {
        k: {
            "median_abs": round(statistics.median(abs(e[k]) for e in per_world.values()), 3),
            "max_abs": round(max(abs(e[k]) for e in per_world.values()), 3),
        }
        for k in (*FIGURES, "forward_scale_se_pct")
        if per_world
    }
    out = {
        "profile": args.profile,
        "worlds": len(worlds),
        "calibrated": len(per_world),
        "refused": refused,
        **summary,
        "cpu_s": round(time.process_time() - cpu0, 1),
    }
    if args.per_world:
        out["per_world"] = per_world
    print(json.dumps(out))


if __name__ == "__main__":
    main()
