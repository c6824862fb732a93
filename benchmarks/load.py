"""Bounded load tests of the REST API on loopback while the robot drives.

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

``--map-downloads``: instead, ``--clients`` threads (default 10) in a process of their own
(clients are other computers, not threads of the server) download the full map
(``GET /api/map``, PLY, read as it streams; a 429 is waited out as its Retry-After says)
in a loop while the robot drives autonomously for ``--seconds`` (default 60), stopped
over REST every ``STOP_EVERY_S`` and started again a second later. Prints ONE JSON object:

- ``min_speed_ratio``: the lowest commanded speed that arrived at the robot while the
  navigator cruised, over the cruise speed (turns in the avoid state, whose speed is 0 by
  design, are left out; a command the dead-man zeroed because the session thread fell
  behind counts as 0);
- ``stop_latency_ms`` {p50, max}: from sending ``POST /api/session/stop`` until both its
  answer arrived and the robot received a zero command (``stop_answer_max_ms``,
  ``stop_zero_max_ms``: each alone);
- ``pipeline_lag_ms`` {p50, p99, max}: from an odometry reading's arrival to the end of
  the pipeline step that consumed it (the session clock; queueing included);
- ``downloads`` completed, ``download_mb_per_s``, ``refused`` (429 answers), ``errors``,
  ``map_points`` at the end, and the keep-alive intervals at the robot as above.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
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
from server.core.events import Event, OdometryReading
from server.core.params import Params
from server.io.recording import McapRecorder, RecordingReader
from server.sim.harness import serve

#: The operator's drive refresh period [s] (the dead-man holds a command 0.5 s).
DRIVE_PERIOD_S = 0.1
#: ``--map-downloads``: a stop over REST this often [s]; driving resumes after ``PAUSE_S``.
STOP_EVERY_S = 12.0
PAUSE_S = 1.0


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


def run_map_load(clients: int = 10, duration_s: float = 60.0) -> dict:
    """Run the map-download load (see the module docstring) and return the figures."""
    rig = RigProcess("fiee_corridor", seed=5, mount=Params().laser.mount.matrix()).start()
    info = rig.info
    source = LiveSource(LiveDevices(info["url"], laser=info["laser"], northstar=info["northstar"]))
    session = Session(source).start()
    lags: list[float] = []

    def lag(event: Event) -> None:  # called in the session thread, after the step
        if isinstance(event, OdometryReading):
            lags.append(session.clock() - event.t)

    try:
        _wait(lambda: session.state.value == "ready", 30, "the devices")
        session.add_recorder(lag)
        app = create_app(session)
        with serve(app) as url:
            figures = _download_while_driving(url, clients, duration_s)
            figures["refused"] = app.state.downloads.refused
        session.remove_recorder(lag)
        cruise = session.params.navigation.cruise_speed
        received = rig.received_commands()
        drives = figures.pop("drives")
        cruising = [
            c for c in received if c.omega == 0.0 and any(a + 0.3 <= c.t <= b for a, b in drives)
        ]
        ratios = [float(np.hypot(c.vx, c.vy)) / cruise for c in cruising]
        slow = [
            round(c.t - drives[0][0], 2) for c, r in zip(cruising, ratios, strict=True) if r < 0.95
        ]
        latencies, answers, zeros = [], [], []
        for t_post, t_answer in figures.pop("stops"):
            zero = next(
                (c.t for c in received if c.t >= t_post and (c.vx, c.vy, c.omega) == (0, 0, 0)),
                np.inf,
            )
            latencies.append(max(t_answer, zero) - t_post)
            answers.append(t_answer - t_post)
            zeros.append(zero - t_post)
        t0, t1 = figures.pop("t0"), figures.pop("t1")
        arrivals = np.array([c.t for c in received])
        ka = _ms(np.diff(arrivals[(arrivals >= t0) & (arrivals <= t1)]))
        stop = _ms(np.array(latencies))
        return {
            "clients": clients,
            "seconds": duration_s,
            "min_speed_ratio": round(min(ratios, default=0.0), 3),
            "cruise_commands": len(ratios),
            "slow_commands_at_s": slow[:10],
            "stops": len(latencies),
            "stop_latency_ms": {"p50": stop["p50"], "max": stop["max"]},
            "stop_answer_max_ms": _ms(np.array(answers))["max"],
            "stop_zero_max_ms": _ms(np.array(zeros))["max"],
            "pipeline_lag_ms": _ms(np.array(lags)),
            **figures,
            "map_points": session.status()["counts"]["points"],
            "keepalive_p99_ms": ka["p99"],
            "keepalive_max_ms": ka["max"],
            "watchdog_stops": rig.watchdog_stops(),
        }
    finally:
        session.close()
        rig.close()


def _downloaders(url: str, clients: int, ready: Any, go: Any, stop: Any, results: Any) -> None:
    """In a process of its own (clients are other computers, not threads of the server):
    once started, set ``ready``; on ``go``, ``clients`` threads download the map until
    ``stop`` is set; put (downloads, bytes, error kinds) on ``results``."""
    ready.set()
    go.wait()
    lock = threading.Lock()
    done = [0, 0]
    errors: list[str] = []

    def downloader() -> None:
        with requests.Session() as http:
            while not stop.is_set():
                try:
                    with http.get(url + "/api/map", stream=True, timeout=60) as r:
                        if r.status_code == 429:
                            stop.wait(float(r.headers.get("Retry-After", "1")))
                            continue
                        if r.status_code != 200:
                            raise requests.HTTPError(f"HTTP {r.status_code}")
                        n = sum(len(piece) for piece in r.iter_content(1 << 20))
                    with lock:
                        done[0] += 1
                        done[1] += n
                except requests.RequestException as exc:
                    with lock:
                        errors.append(type(exc).__name__)

    threads = [threading.Thread(target=downloader, daemon=True) for _ in range(clients)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    results.put((done[0], done[1], errors))


def _download_while_driving(url: str, clients: int, duration_s: float) -> dict:
    ctx = multiprocessing.get_context("spawn")
    ready, go, stop, results = ctx.Event(), ctx.Event(), ctx.Event(), ctx.Queue()
    args = (url, clients, ready, go, stop, results)
    crowd = ctx.Process(target=_downloaders, args=args, daemon=True)
    crowd.start()  # its imports take seconds on a busy machine: before the clock starts
    if not ready.wait(120):
        raise RuntimeError("the download clients' process did not start")
    errors: list[str] = []
    with requests.Session() as op:
        op.post(url + "/api/session/start", json={"mode": "autonomous"}, timeout=10)
        t0 = t_drive = time.monotonic()
        go.set()
        drives, stops = [], []
        while time.monotonic() - t0 < duration_s:
            time.sleep(max(0.0, min(STOP_EVERY_S, t0 + duration_s - time.monotonic())))
            t_post = time.monotonic()
            r = op.post(url + "/api/session/stop", timeout=10)
            t_answer = time.monotonic()
            if r.status_code != 200:
                errors.append(f"stop HTTP {r.status_code}")
            drives.append((t_drive, t_post))
            stops.append((t_post, t_answer))
            if time.monotonic() - t0 + PAUSE_S < duration_s:
                time.sleep(PAUSE_S)
                op.post(url + "/api/session/start", json={"mode": "autonomous"}, timeout=10)
                t_drive = time.monotonic()
        t1 = time.monotonic()
        stop.set()
        downloads, nbytes, crowd_errors = results.get(timeout=120)
        crowd.join(timeout=10)
    errors += crowd_errors
    return {
        "t0": t0 + 0.5,
        "t1": t1,
        "drives": drives,
        "stops": stops,
        "downloads": downloads,
        "download_mb_per_s": round(nbytes / 1e6 / (t1 - t0), 1),
        "errors": len(errors),
        "error_kinds": sorted(set(errors))[:5],
    }


def main() -> None:
    """Command line: ``python benchmarks/load.py [--map-downloads] [--clients N] [--seconds S]``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map-downloads", action="store_true", help="map downloads while driving")
    ap.add_argument("--clients", type=int, help="default 50 (10 with --map-downloads)")
    ap.add_argument("--seconds", type=float, help="default 20 (60 with --map-downloads)")
    ap.add_argument("--folder", type=Path, help="where the recording goes (default: a temp dir)")
    args = ap.parse_args()

    def given(value: Any, default: Any) -> Any:
        return default if value is None else value

    if args.map_downloads:
        print(json.dumps(run_map_load(given(args.clients, 10), given(args.seconds, 60.0))))
    else:
        figures = run_load(given(args.clients, 50), given(args.seconds, 20.0), args.folder)
        print(json.dumps(figures))


if __name__ == "__main__":
    main()
