"""Lockstep simulation speed: simulated seconds per wall second, ray casting included.

Prints one JSON object: for the fiee_corridor two-pass route (about 99 s simulated) the wall
time of the simulation alone (robot, sensors, 10 Hz scans; no pipeline) and its real-time
factor, and the wall time of ``evaluate ... --mode all`` (simulation plus three pipelines).
Wall and CPU (process) times are both given, with the load average: the machine is shared.
Target: >= 100x real time for the simulation, < 60 s for the evaluation.
"""

from __future__ import annotations

import json
import os
import time

from server.core.params import Params
from server.sim.evaluate import evaluate
from server.sim.simulation import LockstepSimulation


def main() -> None:
    mount = Params().laser.mount.matrix()
    walls, cpus = [], []
    for _ in range(3):
        t0, c0 = time.perf_counter(), time.process_time()
        run = LockstepSimulation("fiee_corridor", "two-pass", 1, mount=mount).run()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    c0 = time.process_time()
    result = evaluate("fiee_corridor", "two-pass", 1, "all")
    eval_cpu = time.process_time() - c0
    print(
        json.dumps(
            {
                "route": "fiee_corridor two-pass",
                "simulated_s": round(run.duration_s, 2),
                "events": len(run.events),
                "scans": len(run.scans),
                "simulation_wall_s": round(min(walls), 3),
                "simulation_cpu_s": round(min(cpus), 3),
                "simulation_realtime_factor": round(run.duration_s / min(walls), 1),
                "simulation_realtime_factor_cpu": round(run.duration_s / min(cpus), 1),
                "evaluate_all_elapsed_s": result["elapsed_s"],
                "evaluate_all_cpu_s": round(eval_cpu, 3),
                "evaluate_all_realtime_factor": result["realtime_factor"],
                "load_average_1min": round(os.getloadavg()[0], 2),
            }
        )
    )


if __name__ == "__main__":
    main()
