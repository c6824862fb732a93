"""Drive keep-alive intervals at the robot while the client's process is busy.

Runs the REST emulator in its own process (as the robot is a computer of its own), drives
it with :class:`drivers.robotino_rest.RobotinoClient` for ``--seconds`` (default 20) while
``--load-threads`` Python threads (default 4) spin in the client's process and the caller
keeps reading the laser and odometry, then prints ONE JSON object: the interval p50/p99/max
[ms] between commands as they arrived at the emulator and as the keep-alive sent them, how
many exceeded the robot's 200 ms, the emulator's watchdog stops, and the longest stall of
the host (a sleeping process woken late), which bounds what any process could achieve.
"""

from __future__ import annotations

import argparse
import json
import threading
import time

import numpy as np

from drivers.robotino_rest import RobotinoClient, RobotinoError
from drivers.sim.emulator_process import EmulatorProcess


def _spin(stop: threading.Event) -> None:
    x = 0
    while not stop.is_set():
        for i in range(2000):
            x += i * i


def _stats_ms(iv: np.ndarray) -> dict[str, float]:
    p50, p99 = np.percentile(iv, [50, 99])
    return {
        "p50_ms": round(float(p50) * 1e3, 2),
        "p99_ms": round(float(p99) * 1e3, 2),
        "max_ms": round(float(iv.max()) * 1e3, 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--load-threads", type=int, default=4)
    args = ap.parse_args()

    with EmulatorProcess() as robot, RobotinoClient(robot.url, deadman_s=2.0) as c:
        c.start_keepalive()
        c.set_velocity(0.1, 0.0, 0.2)
        stop = threading.Event()
        load = [
            threading.Thread(target=_spin, args=(stop,), daemon=True)
            for _ in range(args.load_threads)
        ]
        for t in load:
            t.start()
        time.sleep(0.2)
        t0 = time.monotonic()
        reads = failed_reads = 0
        while time.monotonic() - t0 < args.seconds:
            c.set_velocity(0.1, 0.0, 0.2)
            try:
                c.scan0()
                c.odometry()
                reads += 1
            except RobotinoError:
                failed_reads += 1
        t1 = time.monotonic()
        stop.set()
        for t in load:
            t.join()
        arrivals = np.array([g.t for g in robot.received_commands() if t0 <= g.t <= t1])
        sent = c.keepalive_send_times()
        sent = sent[(sent >= t0) & (sent <= t1)]
        stalls = [d for t, d in robot.stalls() if t0 <= t <= t1]
        watchdog = robot.watchdog_stops()
    at_robot = np.diff(arrivals)
    print(
        json.dumps(
            {
                "benchmark": "keepalive",
                "seconds": round(t1 - t0, 2),
                "load_threads": args.load_threads,
                "commands": len(arrivals),
                "at_robot": _stats_ms(at_robot),
                "at_client": _stats_ms(np.diff(sent)),
                "gaps_over_200ms": int(np.sum(at_robot > 0.2)),
                "watchdog_stops": watchdog,
                "caller_reads": reads,
                "caller_failed_reads": failed_reads,
                "host_max_stall_ms": round(max(stalls, default=0.0) * 1e3, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
