"""Accuracy over seeds: ``robotino-slam evaluate`` for fiee_corridor two-pass (seeds 1-10,
every mode) and loop_200m2 loop (seeds 1-3, slam), summarised as one JSON object.

For each mode: the median and the worst seed of trajectory RMS, map p90 and RMS, two-pass
offset, corner error max and false corners, and ``rank_ok_seeds``: the seeds where
increment < thesis < odometry on both trajectory and map RMS. Usage::

    python benchmarks/accuracy.py [--seeds 1-10] [--loop-seeds 1-3]
"""

from __future__ import annotations

import argparse
import json
import statistics

from server.sim.evaluate import evaluate


def _span(text: str) -> list[int]:
    a, _, b = text.partition("-")
    return list(range(int(a), int(b or a) + 1))


def _summary(values: list[float | None]) -> dict[str, float | None]:
    vals = [v for v in values if v is not None]
    if not vals:
        return {"median": None, "max": None}
    return {"median": round(statistics.median(vals), 4), "max": round(max(vals), 4)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="1-10")
    ap.add_argument("--loop-seeds", default="1-3")
    args = ap.parse_args()
    rows: dict[str, dict[str, list]] = {}
    rank_ok = 0
    seeds = _span(args.seeds)
    for seed in seeds:
        r = evaluate("fiee_corridor", "two-pass", seed, "all")["modes"]
        for mode, fig in r.items():
            row = rows.setdefault(
                mode, {k: [] for k in ("traj", "p90", "rms", "off", "corner", "false")}
            )
            row["traj"].append(fig["trajectory"]["ekf"]["rms_m"])
            row["p90"].append(fig["map"]["p90_m"])
            row["rms"].append(fig["map"]["rms_m"])
            row["off"].append(fig["two_pass_lateral_offset_m"])
            row["corner"].append(fig["landmarks"]["corner_error_max_m"])
            row["false"].append(fig["landmarks"]["false_corners"])
        t = {m: r[m]["trajectory"]["ekf"]["rms_m"] for m in r}
        mp = {m: r[m]["map"]["rms_m"] for m in r}
        rank_ok += (t["increment"] < t["thesis"] < t["odometry"]) and (
            mp["increment"] < mp["thesis"] < mp["odometry"]
        )
    loop = [
        evaluate("loop_200m2", "loop", s, "slam")["modes"]["slam"] for s in _span(args.loop_seeds)
    ]
    out = {
        "fiee_two_pass": {
            "seeds": seeds,
            "rank_ok_seeds": rank_ok,
            "modes": {
                mode: {
                    "trajectory_rms_m": _summary(row["traj"]),
                    "map_p90_m": _summary(row["p90"]),
                    "map_rms_m": _summary(row["rms"]),
                    "two_pass_offset_m": _summary(row["off"]),
                    "corner_error_max_m": _summary(row["corner"]),
                    "false_corners_max": max(row["false"]),
                }
                for mode, row in rows.items()
            },
        },
        "loop_slam": {
            "seeds": _span(args.loop_seeds),
            "loop_closure_error_m": _summary([f.get("loop_closure_error_m") for f in loop]),
            "map_p90_m": _summary([f["map"]["p90_m"] for f in loop]),
            "corner_error_max_m": _summary([f["landmarks"]["corner_error_max_m"] for f in loop]),
            "false_corners_max": max(f["landmarks"]["false_corners"] for f in loop),
        },
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
