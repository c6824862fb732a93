"""Ray casting speed: one 682-beam URG-04LX scan against the shipped worlds' solids.

Prints one JSON object: the median time [ms] of one scan (the laser model's ray cast, noise
and codes included) at poses along the loop route, in ``loop_200m2`` as shipped and with
clutter boxes added to about 200 solids, and the same cast without culling (every beam
against every solid). Wall and CPU (process) time are both given, with the load average:
the machine is shared. Target: <= 1 ms per scan against about 200 solids.
"""

from __future__ import annotations

import json
import os
import statistics
import time

import numpy as np

from drivers.sim.laser import BEAM_DIRS, push_broom_mount
from drivers.sim.robot import SimRobot
from drivers.sim.world import WORLDS_DIR, world_from_json

POSES = [(5.0, 1.2, 0.0), (24.8, 6.0, 1.5708), (14.0, 19.3, 3.1416), (1.2, 12.0, -1.5708)]


def clutter_world(n_total: int = 200):
    """loop_200m2 plus boxes of 0.3 m along the outer walls, up to ``n_total`` solids."""
    obj = json.loads((WORLDS_DIR / "loop_200m2.json").read_text())
    rng = np.random.default_rng(0)
    while len(obj["solids"]) < n_total:
        x, y = rng.uniform(0.3, 25.7), rng.choice([0.25, 20.25])
        obj["solids"].append(
            {"kind": "box", "center": [x, y, 0.15], "size": [0.3, 0.3, 0.3], "yaw_deg": 0.0}
        )
    return world_from_json(obj)


def scan_ms(world, reps: int = 300) -> tuple[float, float]:
    """Median (wall, CPU) milliseconds per scan over the POSES."""
    wall, cpu = [], []
    for x, y, th in POSES:
        robot = SimRobot(world, seed=1, start=(x, y, th))
        robot.step(0.2)
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(reps):
            robot.scan()
        wall.append((time.perf_counter() - t0) / reps * 1e3)
        cpu.append((time.process_time() - c0) / reps * 1e3)
    return round(statistics.median(wall), 3), round(statistics.median(cpu), 3)


def uncull_ms(world, reps: int = 30) -> float:
    d = BEAM_DIRS @ push_broom_mount()[:3, :3].T
    o = np.tile([5.0, 1.2, 0.45], (len(d), 1))
    t0 = time.perf_counter()
    for _ in range(reps):
        world.raycast(o, d)
    return (time.perf_counter() - t0) / reps * 1e3


def main() -> None:
    shipped = world_from_json(json.loads((WORLDS_DIR / "loop_200m2.json").read_text()))
    cluttered = clutter_world()
    wall, cpu = scan_ms(shipped)
    c_wall, c_cpu = scan_ms(cluttered)
    print(
        json.dumps(
            {
                "beams": len(BEAM_DIRS),
                "loop_200m2_solids": len(shipped.solids),
                "loop_200m2_scan_ms": wall,
                "loop_200m2_scan_cpu_ms": cpu,
                "cluttered_solids": len(cluttered.solids),
                "cluttered_scan_ms": c_wall,
                "cluttered_scan_cpu_ms": c_cpu,
                "cluttered_no_cull_raycast_ms": round(uncull_ms(cluttered), 3),
                "load_average_1min": round(os.getloadavg()[0], 2),
                "budget_ms": 1.0,
            }
        )
    )


if __name__ == "__main__":
    main()
