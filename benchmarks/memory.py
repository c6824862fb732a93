"""Memory of a long mapping run: what scans, trajectory and map cost per hour.

Prints one JSON object. A simulated two-hour drive (server.sim.synthetic.corridor_stream:
72,000 scans of 513 beams, odometry, IR and NorthStar at 10 Hz, events made as they are
consumed, none held) goes through a fresh :class:`Pipeline` in the ``increment`` mode
without the smoother (the store's own cost), in a child process:

- ``rss_mb_per_hour``: (RSS after the run - RSS before it) / 2 h [MB/h], target <= 150;
- ``rss_before_mb`` / ``rss_after_mb``: the process's resident set around the run [MB];
- ``map_mb``: the map store's arrays (kept ranges and scan parts) at the end [MB];
- ``trajectory_mb``: the filled part of the EKF, odometry, NorthStar and pose s.d. logs
  [MB];
- ``points``: map points; ``bytes_per_point``: ``map_mb`` per point [B];
- ``wall_s``: the run's wall time;
- ``default_rss_mb_per_hour``, ``default_rss_after_mb``, ``default_wall_s``: the same drive
  in the default configuration (``slam`` with the smoother: its keyframe graph on top), in
  a child process of its own.

``--hours`` changes the simulated duration (the figures scale to it).
"""

from __future__ import annotations

import argparse
import gc
import json
import resource
import subprocess
import sys
import time

from server.core.params import Params
from server.core.pipeline import Pipeline
from server.sim.synthetic import corridor_stream

MB = 1e6


def rss_mb() -> float:
    """This process's resident set size now [MB] (/proc/self/statm)."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * resource.getpagesize() / MB


#: The configurations measured, each in a child process of its own (its RSS its own): the
#: store's own cost, and the default configuration (``slam`` with the smoother).
CONFIGS = {
    "filter": {"ekf": {"mode": "increment"}, "smoother": {"enabled": False}},
    "default": {},
}


def measure(config: str, hours: float) -> dict:
    """One run of ``hours`` in configuration ``config`` (:data:`CONFIGS`), in this process."""
    p = Pipeline(Params().updated(CONFIGS[config]))
    gc.collect()
    before = rss_mb()
    t0 = time.perf_counter()
    for ev in corridor_stream(hours * 3600.0):
        p.step(ev)
    p.flush()
    wall = time.perf_counter() - t0
    gc.collect()
    after = rss_mb()
    map_bytes = sum(c.parts.nbytes + c.ranges.nbytes for c in p.map.chunks)
    logs = (p.trajectory, p.odometry_trajectory, p.northstar_trajectory, p.pose_std)
    traj_bytes = sum(log.array.nbytes for log in logs)
    return {
        "rss_mb_per_hour": round((after - before) / hours, 1),
        "rss_before_mb": round(before, 1),
        "rss_after_mb": round(after, 1),
        "map_mb": round(map_bytes / MB, 1),
        "trajectory_mb": round(traj_bytes / MB, 1),
        "points": len(p.map),
        "bytes_per_point": round(map_bytes / max(len(p.map), 1), 2),
        "scans": p.counts.scans,
        "wall_s": round(wall, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=2.0, help="simulated duration [h]")
    ap.add_argument("--child", choices=sorted(CONFIGS), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(measure(args.child, args.hours)))
        return
    runs = {}
    for config in CONFIGS:
        cmd = [sys.executable, __file__, "--hours", str(args.hours), "--child", config]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        runs[config] = json.loads(out)
    default = runs["default"]
    print(
        json.dumps(
            {
                "simulated_h": args.hours,
                **runs["filter"],
                "default_rss_mb_per_hour": default["rss_mb_per_hour"],
                "default_rss_after_mb": default["rss_after_mb"],
                "default_wall_s": default["wall_s"],
            }
        )
    )


if __name__ == "__main__":
    main()
