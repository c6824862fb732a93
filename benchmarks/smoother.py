"""The smoother's cost: how much faster than real time the pipeline runs with it.

One lap of loop_200m2 (route ``loop``, profile ``seed``, development seed 7: the slowest
smoother run of the development seeds) is simulated once; its events are then
fed through the pipeline (``slam``) without the smoother, with it, and with it checking
for relinearization at every keyframe (``smoother.relinearize_skip`` = 1, the old
behaviour). Prints one JSON object:

- ``sim_duration_s``: the lap's simulated seconds;
- ``filter_realtime_factor``, ``smoother_realtime_factor``,
  ``smoother_skip1_realtime_factor``: simulated seconds over the pipeline's CPU seconds
  (the machine is shared: CPU time, not wall time), the last two including the end of the
  run's batch solve;
- ``smoother_cpu_s``, ``smoother_skip1_cpu_s``: the smoother's own share (pipeline CPU
  minus the filter's), and their ratio ``skip1_over_default``;
- ``end_of_run_s``: CPU seconds of the end of the run (the smoother's Levenberg-Marquardt
  batch solve, the map re-projected);
- ``smoothed_position_p90_m``, ``smoothed_position_p90_m_skip1``: the smoothed map's
  position p90 of both smoother runs (both end at the batch solve's optimum, from
  different starts: they differ by millimetres).
"""

from __future__ import annotations

import json
import os
import time

from drivers.sim.world import load_world
from server.core.estimation.smoother import Smoother
from server.core.params import Params
from server.core.pipeline import Pipeline
from server.sim.evaluate import map_figures
from server.sim.simulation import LockstepSimulation

WORLD, ROUTE, SEED = "loop_200m2", "loop", 7


def _run(events, params: Params) -> tuple[float, float, Pipeline]:
    """Feed the events; CPU seconds of the whole run and of its end (``Pipeline.flush``:
    the smoother's batch solve and the map's re-projection)."""
    pipeline = Pipeline(params)
    c0 = time.process_time()
    for ev in events:
        pipeline.step(ev)
    c1 = time.process_time()
    pipeline.flush()
    c2 = time.process_time()
    return c2 - c0, c2 - c1, pipeline


def main() -> None:
    world = load_world(WORLD)
    base = Params().updated({"ekf": {"mode": "slam"}, "smoother": {"enabled": False}})
    run = LockstepSimulation(
        world, ROUTE, SEED, mount=base.laser.mount.matrix(), model=base.robot.layout()
    ).run()
    sim_s = run.duration_s
    cpu_filter, _, _ = _run(run.events, base)
    figures = {}
    for name, skip in (("smoother", 10), ("smoother_skip1", 1)):
        p = base.updated({"smoother": {"enabled": True, "relinearize_skip": skip}})
        cpu, solve, pipeline = _run(run.events, p)
        sm: Smoother = pipeline.smoother
        projected = pipeline.map.project(poses_at=sm.poses_at)
        fig, _ = map_figures(run, projected, lateral_offset=False)
        figures[name] = (cpu, solve, fig["position"]["p90_m"])
    (cpu, solve, p90), (cpu1, _, p90_1) = figures["smoother"], figures["smoother_skip1"]
    print(
        json.dumps(
            {
                "world": WORLD,
                "seed": SEED,
                "sim_duration_s": round(sim_s, 1),
                "filter_realtime_factor": round(sim_s / cpu_filter, 1),
                "smoother_realtime_factor": round(sim_s / cpu, 1),
                "smoother_skip1_realtime_factor": round(sim_s / cpu1, 1),
                "smoother_cpu_s": round(cpu - cpu_filter, 1),
                "smoother_skip1_cpu_s": round(cpu1 - cpu_filter, 1),
                "skip1_over_default": round((cpu1 - cpu_filter) / (cpu - cpu_filter), 2),
                "end_of_run_s": round(solve, 1),
                "smoothed_position_p90_m": round(p90, 4),
                "smoothed_position_p90_m_skip1": round(p90_1, 4),
                "load_average_1min": round(os.getloadavg()[0], 2),
            }
        )
    )


if __name__ == "__main__":
    main()
