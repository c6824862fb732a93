"""Whole-history re-tuning: how long a 30-minute session takes to re-tune, what its history
costs in memory.

Prints one JSON object:

- ``retune_s_30min``: wall seconds from a PATCH of an estimation parameter
  (``Session.update_params``, robot odometry scale) until the re-tuned pipeline is swapped
  in (the re-tune's own clock), for a session that has mapped 30 minutes of the synthetic
  corridor drive (:mod:`server.sim.synthetic`: odometry, IR, NorthStar and 513-beam scans at
  10 Hz, ranges in whole millimetres as the URG reports them; ``increment`` mode without
  the smoother) and goes
  on mapping in real time meanwhile, its status read at the viewer's 5 Hz;
  ``retune_realtime_factor`` = 1800 s / ``retune_s_30min``; target: at most 15 s.
  ``retune_s_30min_slam_smoother``, ``retune_process_cpu_s_slam_smoother``: the same for
  a session in ``slam`` mode with the smoother on (its keyframes' iSAM2 updates and wall
  factors run again too).
  ``retune_process_cpu_s``: the process's CPU time over the same span (the machine is
  shared: wall time grows with the load; the load average is given). ``swap_ms``: how long
  the swap held the session's lock (the tail fed, the pipeline swapped).
  ``live_backlog_max``: the most events waiting for the session thread, sampled at 5 Hz
  while the re-tune ran (a few: live mapping kept up with the real-time events).
- ``history_mb_per_hour``: the event history's bytes (:class:`server.core.event_log.EventLog`)
  per hour for the lockstep simulator's event mix, which is the live robot's (682-beam scans
  at 10 Hz, odometry at 20 Hz, IR, bumper, NorthStar, drive commands at 10 Hz; fiee_corridor
  two-pass); ``history_mb_per_hour_corridor`` for the session above.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator

import numpy as np

from server.app.session import Session
from server.app.sources.replay import ReplaySource
from server.core.event_log import EventLog
from server.core.events import Event, LaserScan
from server.core.params import Params
from server.sim.simulation import LockstepSimulation
from server.sim.synthetic import corridor_stream

SESSION_S = 1800.0
TARGET_S = 15.0


def millimetre_stream(duration_s: float) -> Iterator[Event]:
    """The corridor drive with every range rounded to whole millimetres (the URG's)."""
    for ev in corridor_stream(duration_s):
        if isinstance(ev, LaserScan):
            mm = np.rint(ev.ranges_m * 1000.0)
            ev = LaserScan(ev.t, ev.angles, mm / 1000.0, ev.time_increment, ev.scan_time)
        yield ev


#: The first session: ``increment`` without the smoother.
INCREMENT_PARAMS = Params().updated({"ekf": {"mode": "increment"}, "smoother": {"enabled": False}})
#: The second session: ``slam`` with the smoother on (the defaults), whose re-run is the
#: costly one.
SMOOTHER_PARAMS = Params().updated({"ekf": {"mode": "slam"}, "smoother": {"enabled": True}})

#: The status is read at the viewer's rate (``web.viewer.STATUS_HZ``) while the re-tune runs.
POLL_S = 1 / 5.0


def _wait(cond, timeout_s: float, every_s: float = 0.05) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise TimeoutError("the benchmark's session did not get there in time")
        time.sleep(every_s)


def retune_figures(params: Params) -> dict[str, float]:
    """Map 30 minutes as fast as possible, go on in real time, PATCH, time the re-tune."""
    source = ReplaySource(lambda: millimetre_stream(SESSION_S + 120.0), speed=1.0)
    source.seek(SESSION_S)  # as fast as the session takes them, then in real time
    session = Session(source, params).start()
    try:
        _wait(lambda: session.pipeline.now >= SESSION_S and session.backlog < 20, 1800.0)
        history = session.history
        c0 = time.process_time()
        session.update_params({"robot": {"odometry_scale": {"forward": 1.02}}})
        backlog: list[int] = []

        def finished() -> bool:
            backlog.append(session.backlog)
            return session.status()["retune"]["state"] != "running"

        _wait(finished, 600.0, POLL_S)
        cpu = time.process_time() - c0
        st = session.status()["retune"]
        wall = st["seconds"]  # from the PATCH to the swap, by the re-tune's own clock
        if st["state"] != "done":
            raise RuntimeError(f"the re-tune did not finish: {st}")
        return {
            "session_s": SESSION_S,
            "history_events": st["events"],
            "retune_s_30min": round(wall, 2),
            "retune_process_cpu_s": round(cpu, 2),
            "retune_realtime_factor": round(SESSION_S / wall, 1),
            "retune_target_s": TARGET_S,
            "swap_ms": st["swap_ms"],
            "live_backlog_max": max(backlog),
            "history_mb_per_hour_corridor": round(
                history.nbytes / session.pipeline.now * 3600 / 1e6, 1
            ),
        }
    finally:
        session.close()


def simulator_history_mb_per_hour() -> float:
    """The history's bytes per hour of the lockstep simulator's events."""
    run = LockstepSimulation(
        "fiee_corridor", "two-pass", 1, mount=Params().laser.mount.matrix()
    ).run()
    log = EventLog()
    for ev in run.events:
        log.append(ev)
    span = run.events[-1].t - run.events[0].t
    return round(log.nbytes / span * 3600 / 1e6, 1)


def main() -> None:
    figures = retune_figures(INCREMENT_PARAMS)
    smoothed = retune_figures(SMOOTHER_PARAMS)
    figures["retune_s_30min_slam_smoother"] = smoothed["retune_s_30min"]
    figures["retune_process_cpu_s_slam_smoother"] = smoothed["retune_process_cpu_s"]
    figures["history_mb_per_hour"] = simulator_history_mb_per_hour()
    figures["load_average_1min"] = round(os.getloadavg()[0], 2)
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
