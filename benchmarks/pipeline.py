"""Pipeline throughput: EKF step, projection per scan, events/s and the 10-minute factor.

Prints one JSON object. The 10-minute stream is synthetic (server.sim.synthetic): 6,000 scans
of 513 beams plus odometry, IR and NorthStar headings at 10 Hz; it runs in the default
``increment`` mode (``realtime_factor_10min``) and in ``slam`` (``..._slam``). Each figure
is the median of several repetitions (the machine is shared). ``realtime_factor_2h_slam``:
one run of a 2-hour drive (72,000 scans, 1.4 km) in ``slam``, with the wall landmarks its
state holds at the end (``walls_2h_slam``) and its factor over the first and the last
10 minutes (``realtime_factor_2h_slam_first_10min``, ``..._last_10min``): the cost per scan
must not grow with the distance driven. The machine is shared, so wall time grows with the
load (``load_average_1min`` is given): ``cpu_realtime_factor_*`` are the same figures over
the process's CPU time (``time.process_time``). These runs are the EKF alone, the real-time
front end (``smoother.enabled`` false). ``..._2h_slam_smoother...``: the same 2-hour drive in
the default configuration, ``slam`` with the smoother behind it, with the end of the run's
batch solve (``end_of_run_s_2h_slam_smoother``, CPU seconds, included in the overall
factors) and the longest single step (``max_step_ms_2h_slam_smoother``, CPU). ``--quick``
leaves both 2-hour runs out.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import statistics
import time

import numpy as np

from drivers.omnidrive import PRESETS
from server.core.estimation.ekf import PoseEKF
from server.core.mapping.projection import BeamGeometry, robot_to_world, scan_in_robot_frame
from server.core.params import LaserMount, Params
from server.core.pipeline import Pipeline
from server.sim.synthetic import corridor_stream


def ekf_step_us(n: int = 20_000) -> float:
    ekf = PoseEKF(Params().ekf, PRESETS["robotino2"])
    u = PRESETS["robotino2"].body_to_wheels([0.2, 0.0, 0.05])
    t0 = time.perf_counter()
    for i in range(n):
        ekf.predict(u, 0.1)
        if i % 2:
            ekf.correct_heading(0.01)
    return (time.perf_counter() - t0) / n * 1e6


def projection_us(n: int = 2_000) -> float:
    """One scan to world points with per-beam poses, the beam geometry cached (as the
    pipeline does)."""
    scan = next(e for e in corridor_stream(0.1) if type(e).__name__ == "LaserScan")
    poses = np.zeros((scan.angles.size, 3))
    geometry = BeamGeometry.of(scan.angles, LaserMount().matrix())
    t0 = time.perf_counter()
    for _ in range(n):
        rf = scan_in_robot_frame(scan, geometry, 0.02, 4.0)
        robot_to_world(rf.points, poses[rf.beams])
    return (time.perf_counter() - t0) / n * 1e6


def stream_run(duration_s: float, mode: str = "increment") -> tuple[float, float, int]:
    """Wall and CPU seconds of one run of the synthetic stream (the filter alone), and its
    events."""
    events = list(corridor_stream(duration_s))
    p = Pipeline(Params().updated({"ekf": {"mode": mode}, "smoother": {"enabled": False}}))
    t0, c0 = time.perf_counter(), time.process_time()
    for ev in events:
        p.step(ev)
    p.flush()
    return time.perf_counter() - t0, time.process_time() - c0, len(events)


def long_run(
    smoother: bool = False, duration_s: float = 7200.0, window_s: float = 600.0
) -> dict[str, float]:
    """One ``slam`` run of ``duration_s``, with or without the smoother: its real-time
    factor, overall and over the first and the last ``window_s`` of event time, in wall and
    in CPU time, and the walls in its state at the end (with the smoother also the end of
    the run's CPU seconds and the longest step's CPU milliseconds)."""
    events = list(corridor_stream(duration_s))
    gc.freeze()  # the benchmark's own event list is no garbage: keep it out of the collector
    p = Pipeline(Params().updated({"ekf": {"mode": "slam"}, "smoother": {"enabled": smoother}}))
    first = last = longest = 0.0
    # CPU time at the first events at or after these event times (the windows' bounds)
    marks = (0.0, window_s, duration_s - window_s)
    cpu = [0.0, 0.0, 0.0, 0.0]  # ... and at the end
    k = 0
    t0, c0 = time.perf_counter(), time.process_time()
    for ev in events:
        while k < len(marks) and ev.t >= marks[k]:
            cpu[k] = time.process_time()
            k += 1
        t, c = time.perf_counter(), time.process_time()
        p.step(ev)
        dt = time.perf_counter() - t
        longest = max(longest, time.process_time() - c)
        if ev.t < window_s:
            first += dt
        elif ev.t >= duration_s - window_s:
            last += dt
    c_end = time.process_time()
    p.flush()
    wall, cpu[3] = time.perf_counter() - t0, time.process_time()
    gc.unfreeze()
    key = "2h_slam_smoother" if smoother else "2h_slam"
    out = {
        f"realtime_factor_{key}": round(duration_s / wall, 1),
        f"realtime_factor_{key}_first_10min": round(window_s / first, 1),
        f"realtime_factor_{key}_last_10min": round(window_s / last, 1),
        f"cpu_realtime_factor_{key}": round(duration_s / (cpu[3] - c0), 1),
        f"cpu_realtime_factor_{key}_first_10min": round(window_s / (cpu[1] - cpu[0]), 1),
        f"cpu_realtime_factor_{key}_last_10min": round(window_s / (c_end - cpu[2]), 1),
        f"walls_{key}": p.estimator.filter.n_walls,
    }
    if smoother:
        out[f"end_of_run_s_{key}"] = round(cpu[3] - c_end, 1)
        out[f"max_step_ms_{key}"] = round(longest * 1e3, 1)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="leave the 2-hour runs out")
    args = parser.parse_args()
    reps = 3
    ekf = statistics.median(ekf_step_us() for _ in range(reps))
    proj = statistics.median(projection_us() for _ in range(reps))
    runs = [stream_run(600.0) for _ in range(reps)]
    wall = statistics.median(r[0] for r in runs)
    runs_slam = [stream_run(600.0, "slam") for _ in range(reps)]
    wall_slam = statistics.median(r[0] for r in runs_slam)
    n = runs[0][2]
    print(
        json.dumps(
            {
                "ekf_step_us": round(ekf, 2),
                "projection_us_per_scan": round(proj, 2),
                "events_per_s": round(n / wall),
                "realtime_factor_10min": round(600.0 / wall, 1),
                "realtime_factor_10min_slam": round(600.0 / wall_slam, 1),
                "cpu_realtime_factor_10min": round(
                    600.0 / statistics.median(r[1] for r in runs), 1
                ),
                "cpu_realtime_factor_10min_slam": round(
                    600.0 / statistics.median(r[1] for r in runs_slam), 1
                ),
                "events_10min": n,
                "repetitions": reps,
                **({} if args.quick else long_run()),
                **({} if args.quick else long_run(smoother=True)),
                "load_average_1min": round(os.getloadavg()[0], 2),
            }
        )
    )


if __name__ == "__main__":
    main()
