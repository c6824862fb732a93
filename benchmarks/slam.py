"""SLAM (EKF mode ``slam``) cost and accuracy on synthetic drifting odometry.

Two runs, both with systematic odometry errors (turns over-counted 0.5 %, heading bias
1 mrad/m, length +1 %): a two-pass corridor (20 m there, 180 deg turn, back) and a
rectangular corridor loop (14 x 10 m centre line, one lap plus 6 m). Prints one JSON object:
per run the lateral error max of odometry alone and of SLAM [m], the position error where
the lap closes [m] (loop), walls in the state, and the filter's time per scan [ms]
(prediction + wall-base observation).
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drivers.omnidrive import PRESETS
from server.core.estimation.slam import WallSlamEKF
from server.core.params import FilterParams
from server.sim.synthetic_corridor import drifting_increments, drive, observations

DRIVE = PRESETS["robotino2"]
DT = 0.1


def _run(poses: np.ndarray, walls: np.ndarray, use_walls: bool) -> tuple[np.ndarray, float, int]:
    ekf = WallSlamEKF(FilterParams(mode="slam"), DRIVE)
    obs = observations(poses, walls)
    est = [ekf.state]
    t0 = time.perf_counter()
    for k, inc in enumerate(drifting_increments(poses), start=1):
        ekf.predict(DRIVE.body_to_wheels(inc / DT), DT)
        if use_walls and len(obs[k][1]):
            ekf.observe_wall_base(*obs[k])
        est.append(ekf.state)
    ms = (time.perf_counter() - t0) * 1e3 / (len(poses) - 1)
    return np.array(est), ms, ekf.n_walls


def main() -> None:
    corridor = np.array(
        [[-1, 1, 21, 1], [-1, -1, 21, -1], [21, -1, 21, 1], [-1, -1, -1, 1]], dtype=float
    )
    two_pass = drive((0.0, 0.0, 0.0), [("forward", 20.0), ("turn", math.pi), ("forward", 20.0)])
    outer = [(-1, -1), (15, -1), (15, 11), (-1, 11)]
    inner = [(1, 1), (13, 1), (13, 9), (1, 9)]
    loop_walls = np.array(
        [[*r[i], *r[(i + 1) % 4]] for r in (outer, inner) for i in range(4)], dtype=float
    )
    legs = []
    for length in (14.0, 10.0, 14.0, 10.0):
        legs += [("forward", length), ("turn", math.pi / 2)]
    lap = len(drive((0.0, 0.0, 0.0), legs)) - 1
    loop = drive((0.0, 0.0, 0.0), [*legs, ("forward", 6.0)])
    out: dict[str, object] = {}
    odo, _, _ = _run(two_pass, corridor, use_walls=False)
    est, ms, n_walls = _run(two_pass, corridor, use_walls=True)
    out["two_pass"] = {
        "scans": len(two_pass),
        "lateral_error_max_m_odometry": round(float(np.abs(odo[:, 1] - two_pass[:, 1]).max()), 4),
        "lateral_error_max_m_slam": round(float(np.abs(est[:, 1] - two_pass[:, 1]).max()), 4),
        "walls": n_walls,
        "ms_per_scan": round(ms, 3),
    }
    odo, _, _ = _run(loop, loop_walls, use_walls=False)
    est, ms, n_walls = _run(loop, loop_walls, use_walls=True)
    out["loop"] = {
        "scans": len(loop),
        "lap_error_m_odometry": round(float(np.hypot(*(odo[lap, :2] - loop[lap, :2]))), 4),
        "lap_error_m_slam": round(float(np.hypot(*(est[lap, :2] - loop[lap, :2]))), 4),
        "walls": n_walls,
        "ms_per_scan": round(ms, 3),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
