"""Accuracy over seeds, worlds and error profiles, summarised as one JSON object.

Per profile (``--profiles``: ``seed``, ``realistic``; with ``--calibrate`` also each
profile run after the calibration routine, keyed ``<profile>+calibrate``):

- ``fiee_two_pass``: fiee_corridor two-pass, seeds ``--seeds`` (1-10), every mode in
  ``--fiee-modes`` (all): per mode the median and worst seed of trajectory RMS, map
  position p90, along-track p90, surface p90 (the old ``map p90``) and RMS, two-pass
  offset, corner error max and false corners; ``rank_ok_seeds`` counts the seeds where
  increment < thesis < odometry on both trajectory and surface RMS.
- ``loop_slam``: loop_200m2 loop, seeds ``--loop-seeds`` (1-3), slam: loop closure, map
  position and surface p90, corner error max, false corners.
- ``random``: the reported random worlds ``--worlds`` (1-20, see
  drivers/sim/random_world.REPORTED_WORLDS; never tune on them), each route in
  ``--routes``, slam, robot seed = world number: median and worst of map position p90,
  surface p90, along-track p90, trajectory RMS, loop closure (loop), corner error max,
  false corners (total) and the fraction of passed corners missed.

Each ``slam`` block also holds ``smoothed``: the same run's map scored with the smoother's
trajectory (``evaluate``'s ``smoothed``): median and worst of map position, along-track
and surface p90 and loop closure (and, for the random worlds, position p90 per world),
and the corners detected with that trajectory (corner error max, false corners in all,
fraction of the passed corners missed).

Each block also holds ``true_trajectory``: median and worst of map position and along-track
p90 with the same scans projected with the true poses (``evaluate``'s
``map_true_trajectory``), the floor no trajectory estimate can go below (the laser's noise,
the mount's error left, the floor's tilt).

A run whose calibration routine fails (no plain wall at the start) is listed under
``calibration_failed`` and left out of the figures. Progress goes to stderr, the JSON
object to stdout. Usage::

    python benchmarks/accuracy.py [--profiles seed,realistic] [--calibrate] [--seeds 1-10]
        [--loop-seeds 1-3] [--worlds 1-20] [--routes two-pass,loop] [--skip fiee,loop,random]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

from drivers.sim.random_world import REPORTED_WORLDS
from server.core.calibration import CalibrationError
from server.sim.evaluate import evaluate


def _span(text: str) -> list[int]:
    a, _, b = text.partition("-")
    return list(range(int(a), int(b or a) + 1))


def _summary(values: list[float | None]) -> dict[str, float | None]:
    vals = [v for v in values if v is not None]
    if not vals:
        return {"median": None, "max": None}
    return {"median": round(statistics.median(vals), 4), "max": round(max(vals), 4)}


class Runs:
    """Runs ``evaluate`` and keeps the runs whose calibration routine failed (``failed``:
    reported, then left out of the figures)."""

    def __init__(self) -> None:
        self.failed: list[str] = []

    def __call__(
        self, world: str, route: str, seed: int, mode: str, profile: str, calibrate: bool
    ) -> dict | None:
        t0 = time.perf_counter()
        try:
            r = evaluate(world, route, seed, mode, profile=profile, calibrate=calibrate)
        except CalibrationError as exc:
            self.failed.append(f"{world} {route} seed {seed} {profile}: {exc}")
            print(self.failed[-1], file=sys.stderr, flush=True)
            return None
        print(
            f"{world} {route} seed {seed} {profile}{'+calibrate' if calibrate else ''}: "
            f"{time.perf_counter() - t0:.0f} s",
            file=sys.stderr,
            flush=True,
        )
        return r


def _map_keys(fig: dict) -> dict[str, float | None]:
    m = fig["map"]
    return {
        "position_p90": m["position"]["p90_m"],
        "along_p90": m["along_track_p90_m"],
        "surface_p90": m["surface"]["p90_m"],
        "surface_rms": m["surface"]["rms_m"],
    }


def _corners(landmarks: list[dict]) -> dict:
    """Corner figures of runs' ``landmarks`` blocks: corner error max (median and worst),
    false corners in all, the fraction of the passed corners missed."""
    passed = sum(lm["corners_passed"] for lm in landmarks)
    missed = sum(lm["missed_corners"] for lm in landmarks)
    return {
        "corner_error_max_m": _summary([lm["corner_error_max_m"] for lm in landmarks]),
        "false_corners_total": sum(lm["false_corners"] for lm in landmarks),
        "corners_missed_fraction": round(missed / passed, 4) if passed else None,
    }


def _smoothed(figs: list[dict]) -> dict:
    """The smoother's figures of ``figs`` (slam runs), median and worst: map position,
    along-track and surface p90, loop closure (route loop); its corners (:func:`_corners`,
    the landmarks detected with its trajectory)."""
    sm = [f["smoothed"] for f in figs if "map" in f.get("smoothed", {})]
    if not sm:
        return {"runs": 0}
    maps = [_map_keys(f) for f in sm]
    return {
        "map_position_p90_m": _summary([m["position_p90"] for m in maps]),
        "map_along_track_p90_m": _summary([m["along_p90"] for m in maps]),
        "map_surface_p90_m": _summary([m["surface_p90"] for m in maps]),
        "loop_closure_error_m": _summary([f.get("loop_closure_error_m") for f in sm]),
        **_corners([f["landmarks"] for f in sm if "landmarks" in f]),
    }


def _true_trajectory(figs: list[dict]) -> dict:
    """Median and worst map position and along-track p90 of ``figs`` with the true poses."""
    true = [f["map_true_trajectory"] for f in figs]
    return {
        "map_position_p90_m": _summary([t["position"]["p90_m"] for t in true]),
        "map_along_track_p90_m": _summary([t["along_track_p90_m"] for t in true]),
    }


def fiee(run: Runs, seeds: list[int], modes: str, profile: str, calibrate: bool) -> dict:
    """fiee_corridor two-pass over ``seeds`` (module docstring)."""
    rows: dict[str, dict[str, list]] = {}
    smoothed: dict[str, list[dict]] = {}
    per_mode: dict[str, list[dict]] = {}
    rank_ok = 0
    for seed in seeds:
        res = run("fiee_corridor", "two-pass", seed, modes, profile, calibrate)
        if res is None:
            continue
        r = res["modes"]
        for mode, fig in r.items():
            per_mode.setdefault(mode, []).append(fig)
            if "smoothed" in fig:
                smoothed.setdefault(mode, []).append(fig)
            row = rows.setdefault(mode, {})
            vals = {
                "traj": fig["trajectory"]["ekf"]["rms_m"],
                **_map_keys(fig),
                "off": fig["two_pass_lateral_offset_m"],
                "corner": fig["landmarks"]["corner_error_max_m"],
                "false": fig["landmarks"]["false_corners"],
            }
            for k, v in vals.items():
                row.setdefault(k, []).append(v)
        if {"thesis", "increment", "odometry"} <= set(r):
            t = {m: r[m]["trajectory"]["ekf"]["rms_m"] for m in r}
            mp = {m: r[m]["map"]["rms_m"] for m in r}
            rank_ok += (t["increment"] < t["thesis"] < t["odometry"]) and (
                mp["increment"] < mp["thesis"] < mp["odometry"]
            )
    return {
        "seeds": seeds,
        "rank_ok_seeds": rank_ok,
        "modes": {
            mode: {
                "trajectory_rms_m": _summary(row["traj"]),
                "map_position_p90_m": _summary(row["position_p90"]),
                "map_along_track_p90_m": _summary(row["along_p90"]),
                "map_surface_p90_m": _summary(row["surface_p90"]),
                "map_surface_rms_m": _summary(row["surface_rms"]),
                "two_pass_offset_m": _summary(row["off"]),
                "corner_error_max_m": _summary(row["corner"]),
                "false_corners_max": max(row["false"]),
                "true_trajectory": _true_trajectory(per_mode[mode]),
                **({"smoothed": _smoothed(smoothed[mode])} if mode in smoothed else {}),
            }
            for mode, row in rows.items()
        },
    }


def loop(run: Runs, seeds: list[int], profile: str, calibrate: bool) -> dict:
    """loop_200m2 loop in slam over ``seeds``."""
    runs = {s: run("loop_200m2", "loop", s, "slam", profile, calibrate) for s in seeds}
    figs = [r["modes"]["slam"] for r in runs.values() if r is not None]
    if not figs:
        return {"seeds": seeds, "runs": 0}
    return {
        "seeds": [s for s, r in runs.items() if r is not None],
        "loop_closure_error_m": _summary([f.get("loop_closure_error_m") for f in figs]),
        "map_position_p90_m": _summary([f["map"]["position"]["p90_m"] for f in figs]),
        "map_surface_p90_m": _summary([f["map"]["surface"]["p90_m"] for f in figs]),
        "corner_error_max_m": _summary([f["landmarks"]["corner_error_max_m"] for f in figs]),
        "false_corners_max": max(f["landmarks"]["false_corners"] for f in figs),
        "true_trajectory": _true_trajectory(figs),
        "smoothed": _smoothed(figs),
    }


def random_worlds(
    run: Runs, worlds: list[int], routes: list[str], profile: str, calibrate: bool
) -> dict:
    """The reported random worlds in slam, each route (module docstring)."""
    out: dict = {"worlds": worlds, "routes": {}}
    for route in routes:
        runs = {n: run(f"random:{n}", route, n, "slam", profile, calibrate) for n in worlds}
        done = [n for n, r in runs.items() if r is not None]
        figs = [runs[n]["modes"]["slam"] for n in done]
        if not figs:
            out["routes"][route] = {"runs": 0}
            continue
        out["routes"][route] = {
            "map_position_p90_m": _summary([f["map"]["position"]["p90_m"] for f in figs]),
            "map_surface_p90_m": _summary([f["map"]["surface"]["p90_m"] for f in figs]),
            "map_along_track_p90_m": _summary([f["map"]["along_track_p90_m"] for f in figs]),
            "trajectory_rms_m": _summary([f["trajectory"]["ekf"]["rms_m"] for f in figs]),
            "loop_closure_error_m": _summary([f.get("loop_closure_error_m") for f in figs]),
            **_corners([f["landmarks"] for f in figs]),
            "per_world_position_p90_m": {
                n: round(f["map"]["position"]["p90_m"], 4) for n, f in zip(done, figs, strict=True)
            },
            "true_trajectory": _true_trajectory(figs),
            "smoothed": {
                **_smoothed(figs),
                "per_world_position_p90_m": {
                    n: round(f["smoothed"]["map"]["position"]["p90_m"], 4)
                    for n, f in zip(done, figs, strict=True)
                    if "map" in f.get("smoothed", {})
                },
            },
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--profiles", default="seed,realistic")
    ap.add_argument("--calibrate", action="store_true", help="also run each after calibrate")
    ap.add_argument("--seeds", default="1-10")
    ap.add_argument("--fiee-modes", default="all")
    ap.add_argument("--loop-seeds", default="1-3")
    ap.add_argument("--worlds", default=f"{REPORTED_WORLDS[0]}-{REPORTED_WORLDS[-1]}")
    ap.add_argument("--routes", default="two-pass,loop")
    ap.add_argument("--skip", default="", help="comma list of fiee, loop, random")
    args = ap.parse_args()
    skip = set(filter(None, args.skip.split(",")))
    t0 = time.perf_counter()
    run = Runs()
    out: dict = {}
    for profile in args.profiles.split(","):
        for calibrate in (False, True) if args.calibrate else (False,):
            key = f"{profile}+calibrate" if calibrate else profile
            res: dict = {}
            if "fiee" not in skip:
                res["fiee_two_pass"] = fiee(
                    run, _span(args.seeds), args.fiee_modes, profile, calibrate
                )
            if "loop" not in skip:
                res["loop_slam"] = loop(run, _span(args.loop_seeds), profile, calibrate)
            if "random" not in skip:
                res["random"] = random_worlds(
                    run, _span(args.worlds), args.routes.split(","), profile, calibrate
                )
            out[key] = res
    out["calibration_failed"] = run.failed
    out["elapsed_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
