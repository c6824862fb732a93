"""Re-detection time of landmarks over a whole map: 10,000 scans (20,000 wall-base points).

A rectangular corridor loop (outer 32 x 22 m, 2 m wide) driven twice at 2 cm per scan gives
the two wall-base sequences; :func:`server.core.landmarks.detection.detect` is timed on them for
both
extractors. Prints one JSON object: median and max wall time of the repeats [ms], the median
CPU time [ms] (the figure that does not depend on other load on the machine), walls,
corners and the evaluation against the true walls and corners.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from server.core.landmarks.detection import detect
from server.core.params import LandmarkParams
from server.sim.landmark_eval import evaluate_landmarks
from server.sim.synthetic_corridor import drive, sequences_from

N_SCANS = 10_000
REPEATS = 15


def loop_world() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Walls and corners of a rectangular corridor loop and a 10,000-pose route driving it."""
    outer = [(-1, -1), (31, -1), (31, 21), (-1, 21)]
    inner = [(1, 1), (29, 1), (29, 19), (1, 19)]
    walls = []
    for ring in (outer, inner):
        for i in range(4):
            walls.append([*ring[i], *ring[(i + 1) % 4]])
    legs = []
    for _ in range(2):
        for length in (30.0, 20.0, 30.0, 20.0):
            legs += [("forward", length), ("turn", np.pi / 2)]
    poses = drive((0.0, 0.0, 0.0), legs)
    return np.array(walls, dtype=float), np.array(outer + inner, dtype=float), poses[:N_SCANS]


def main() -> None:
    walls, corners, poses = loop_world()
    seq = sequences_from(poses, walls, noise_m=0.005)
    out: dict[str, object] = {"scans": len(poses), "wall_base_points": len(seq)}
    for extractor in ("incremental", "split_merge"):
        params = LandmarkParams(extractor=extractor)
        times, cpu = [], []
        for _ in range(REPEATS):
            t0, c0 = time.perf_counter(), time.process_time()
            lm = detect(seq, params)
            times.append((time.perf_counter() - t0) * 1e3)
            cpu.append((time.process_time() - c0) * 1e3)
        out[extractor] = {
            "redetect_ms_10k_scans": round(statistics.median(times), 2),
            "redetect_ms_max": round(max(times), 2),
            "redetect_cpu_ms_median": round(statistics.median(cpu), 2),
            "walls": len(lm.walls),
            "corners": len(lm.corners),
            "landmarks": evaluate_landmarks(lm, walls, corners),
        }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
