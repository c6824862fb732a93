"""A bounded load test of the REST API on loopback while the robot is driven manually.

The live stack on its real protocols: the simulated robot behind its emulators in a
process of its own, as the robot is a computer of its own
(:class:`drivers.sim.rig_process.RigProcess`); in this process the real drivers
(:class:`LiveSource`),
the session, an MCAP recording of every event, and the FastAPI app under uvicorn on a free
127.0.0.1 port. ``--clients`` threads (default 50) hammer ``GET /api/status`` and
``GET /api/params`` for ``--seconds`` (default 20) while one operator thread refreshes
``POST /api/drive`` every 100 ms in manual mode. Prints ONE JSON object:

- ``requests_per_s``: successful status/params answers per second (``errors``: others);
- ``keepalive_max_ms`` (and p50/p99, ``keepalive_sends``): intervals between the drive
  commands as they arrived at the robot (the emulator's log); the robot stops above
  200 ms (``watchdog_stops``). ``client_send_max_ms``: the same between the keep-alive's
  *acknowledged* sends (a send whose answer came late counts as failed there, though the
  robot got it: informational);
- ``events_consumed`` by the session during the recording, ``events_recorded`` read back
  from the file, ``events_lost`` their difference plus the recorder's dropped count;
- ``drive_latency_max_ms``: the slowest manual drive refresh.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import requests

from drivers.sim.rig_process import RigProcess
from server.app.api.app import create_app
from server.app.session import Session
from server.app.sources.live import LiveDevices, LiveSource
from server.core.events import Event
from server.core.params import Params
from server.io.recording import McapRecorder, RecordingReader
from server.sim.harness import serve

#: The operator's drive refresh period [s] (the dead-man holds a command 0.5 s).
DRIVE_PERIOD_S = 0.1


class CountingRecorder:
    """Counts every event the session hands over, then records it."""

    def __init__(self, recorder: McapRecorder) -> None:
        self.recorder = recorder
        self.count = 0

    def __call__(self, event: Event) -> None:
        self.count += 1
        self.recorder(event)


def _ms(values: np.ndarray) -> dict[str, float]:
    if values.size == 0:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0}
    p50, p99 = np.percentile(values, [50, 99])
    return {
        "p50": round(p50 * 1e3, 1),
        "p99": round(p99 * 1e3, 1),
        "max": round(values.max() * 1e3, 1),
    }


def _wait(cond: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out waiting for {what}")
        time.sleep(0.05)


def run_load(clients: int = 50, duration_s: float = 20.0, folder: Path | None = None) -> dict:
    """Run the load (see the module docstring) and return the figures."""
    folder = Path(folder or tempfile.mkdtemp(prefix="load-"))
    rig = RigProcess("fiee_corridor", seed=5, mount=Params().laser.mount.matrix()).start()
    info = rig.info
    source = LiveSource(LiveDevices(info["url"], laser=info["laser"], northstar=info["northstar"]))
    session = Session(source).start()
    try:
        _wait(lambda: session.state.value == "ready", 30, "the devices")
        with session.reading() as pipeline:
            mcap = McapRecorder(folder / "load.mcap", pipeline.params, pipeline=pipeline)
            counter = CountingRecorder(mcap)
            session.add_recorder(counter)
        with serve(create_app(session)) as url:
            figures = _hammer(url, clients, duration_s, session, source)
        session.remove_recorder(counter)
        counts = mcap.close()
        recorded = sum(1 for _ in RecordingReader(mcap.path).events())
        t0, t1 = figures.pop("t0"), figures.pop("t1")
        sends = source.robot.keepalive_send_times()
        sends = sends[(sends >= t0) & (sends <= t1)]
        arrivals = np.array([c.t for c in rig.received_commands()])
        arrivals = arrivals[(arrivals >= t0) & (arrivals <= t1)]
        ka = _ms(np.diff(arrivals))
        client = _ms(np.diff(sends))
        return {
            "clients": clients,
            "seconds": duration_s,
            **figures,
            "keepalive_sends": int(arrivals.size),
            "keepalive_p50_ms": ka["p50"],
            "keepalive_p99_ms": ka["p99"],
            "keepalive_max_ms": ka["max"],
            "client_send_max_ms": client["max"],
            "watchdog_stops": rig.watchdog_stops(),
            "events_consumed": counter.count,
            "events_recorded": recorded,
            "events_dropped": counts.dropped,
            "events_lost": counter.count - recorded + counts.dropped,
        }
    finally:
        session.close()
        rig.close()


def _hammer(
    url: str, clients: int, duration_s: float, session: Session, source: LiveSource
) -> dict:
    stop = threading.Event()
    lock = threading.Lock()
    ok = [0]
    errors: list[str] = []
    drive_lat: list[float] = []

    def client() -> None:
        with requests.Session() as http:
            paths = ("/api/status", "/api/params")
            i = 0
            while not stop.is_set():
                try:
                    r = http.get(url + paths[i % 2], timeout=10)
                    good = r.status_code == 200
                    detail = f"HTTP {r.status_code}"
                except requests.RequestException as exc:
                    good, detail = False, type(exc).__name__
                with lock:
                    if good:
                        ok[0] += 1
                    else:
                        errors.append(detail)
                i += 1

    def operator() -> None:
        with requests.Session() as http:
            k = 0
            next_t = time.monotonic()
            while not stop.is_set():
                vx = 0.1 if (k // 20) % 2 == 0 else -0.1  # 2 s forward, 2 s back
                t = time.monotonic()
                r = http.post(url + "/api/drive", json={"vx": vx}, timeout=10)
                drive_lat.append(time.monotonic() - t)
                if r.status_code != 200:
                    with lock:
                        errors.append(f"drive HTTP {r.status_code}: {r.text[:80]}")
                k += 1
                next_t += DRIVE_PERIOD_S
                stop.wait(max(0.0, next_t - time.monotonic()))

    r = requests.post(url + "/api/session/start", json={"mode": "manual"}, timeout=10)
    r.raise_for_status()
    threads = [threading.Thread(target=client, daemon=True) for _ in range(clients)]
    threads.append(threading.Thread(target=operator, daemon=True))
    t0 = time.monotonic()
    for th in threads:
        th.start()
    stop.wait(duration_s)
    stop.set()
    for th in threads:
        th.join(timeout=15)
    t1 = time.monotonic()
    requests.post(url + "/api/session/stop", timeout=10)
    _wait(lambda: session.backlog == 0, 10, "the session to catch up")
    return {
        "t0": t0 + 0.5,  # the first drive command reaches the keep-alive
        "t1": t1,
        "requests": ok[0],
        "requests_per_s": round(ok[0] / (t1 - t0), 1),
        "errors": len(errors),
        "error_kinds": sorted(set(errors))[:5],
        "drive_refreshes": len(drive_lat),
        "drive_latency_max_ms": round(max(drive_lat, default=0.0) * 1e3, 1),
        "robot_ok": source.devices()["robot"].ok,
    }


def main() -> None:
    """Command line: ``python benchmarks/load.py [--clients N] [--seconds S]``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--folder", type=Path, help="where the recording goes (default: a temp dir)")
    args = ap.parse_args()
    print(json.dumps(run_load(args.clients, args.seconds, args.folder)))


if __name__ == "__main__":
    main()
