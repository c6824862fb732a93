"""Lockstep simulation speed: simulated seconds per wall second, ray casting included.

Prints one JSON object: for the fiee_corridor two-pass route (about 99 s simulated) the wall
time of the simulation alone (robot, sensors, 10 Hz scans; no pipeline) and its real-time
factor, and the wall time of ``evaluate ... --mode all`` (simulation plus three pipelines).
Target: >= 100x real time for the simulation, < 60 s for the evaluation.
"""

from __future__ import annotations

import json
import time

from server.evaluate import evaluate
from server.params import Params
from server.simulation import LockstepSimulation


def main() -> None:
    mount = Params().laser.mount.matrix()
    best = None
    for _ in range(3):
        t0 = time.perf_counter()
        run = LockstepSimulation("fiee_corridor", "two-pass", 1, mount=mount).run()
        wall = time.perf_counter() - t0
        best = wall if best is None else min(best, wall)
    result = evaluate("fiee_corridor", "two-pass", 1, "all")
    print(
        json.dumps(
            {
                "route": "fiee_corridor two-pass",
                "simulated_s": round(run.duration_s, 2),
                "events": len(run.events),
                "scans": len(run.scans),
                "simulation_wall_s": round(best, 3),
                "simulation_realtime_factor": round(run.duration_s / best, 1),
                "evaluate_all_elapsed_s": result["elapsed_s"],
                "evaluate_all_realtime_factor": result["realtime_factor"],
            }
        )
    )


if __name__ == "__main__":
    main()
