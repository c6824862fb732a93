"""Live-viewing latency: from a laser scan's time stamp to its points reaching a browser.

Set-up: a session replays the synthetic corridor drive (:func:`server.synthetic.
corridor_stream`, 513 beams at 10 Hz, about 5,100 points a second) in real time for
``--duration`` seconds (default 300: about 1.5 M points, more than the 1 M required), the
viewer serves it, and Debian's chromium (headless, via Playwright) shows the page the
whole time.

Method:

- *Scan time stamp.* The replay emits each event when its own time stamp comes due
  (wall = start + (t - t_first) / speed), so the wall time at which the source hands a
  :class:`LaserScan` to the session *is* the scan's time stamp on the wall clock; a thin
  wrapper around the replay source records it (``time.time()``) per scan.
- *Arrival in the browser.* viser's client runs its websocket in a Web Worker, out of
  reach of a page init script, so the arrival is taken where Chromium reports the frame:
  Playwright's ``framereceived`` event (Chromium's DevTools protocol relays each frame
  its network stack received). The Python handler stamps it with ``time.time()`` and
  decodes it (:mod:`web.wire`) to find the map-chunk updates and how many points each
  carries. The relay (browser -> Playwright driver -> Python) only adds delay, so the
  figure is an upper bound on the arrival at the browser.
- *Per scan.* After the run, each point's beam time (the map's ``t`` field) gives its
  scan; a scan's latency is the arrival of the first chunk update that contains its last
  point, minus the scan's time stamp. This includes the pipeline waiting for odometry to
  cover the scan (up to one odometry period, 100 ms), the viewer's update period, the
  send and the browser's main thread.

Prints one JSON object: ``scan_to_browser_latency_ms`` {p50, p95, max, n},
``points``, ``chunks``, ``duration_s``, and ``keepalive_interval_ms``: null here, since
this branch has no robot emulator to drive (see ``notes``).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from typing import Any

import numpy as np

from server.events import DriveCommand, Event, LaserScan
from server.session import Session
from server.sources import Clock, DeviceStatus, Emit
from server.sources.replay import ReplaySource
from server.synthetic import corridor_stream
from web.viewer import Viewer
from web.wire import decode_frame

CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


class StampedReplay:
    """A replay source that records the wall time each laser scan is handed over."""

    def __init__(self, inner: ReplaySource) -> None:
        self.inner = inner
        self.name = inner.name
        self.scan_wall: dict[float, float] = {}
        self._lock = threading.Lock()

    def start(self, emit: Emit, clock: Clock) -> None:
        """Start the replay, stamping scans on their way to the session."""

        def stamped(event: Event) -> None:
            if isinstance(event, LaserScan):
                with self._lock:
                    self.scan_wall[event.t] = time.time()
            emit(event)

        self.inner.start(stamped, clock)

    def send_command(self, command: DriveCommand) -> None:
        """A replay moves nothing."""
        self.inner.send_command(command)

    def devices(self) -> dict[str, DeviceStatus]:
        """The replay's status."""
        return self.inner.devices()

    @property
    def connected(self) -> bool:
        """Always connected."""
        return self.inner.connected

    @property
    def finished(self) -> bool:
        """True at the end of the stream."""
        return self.inner.finished

    def close(self) -> None:
        """Stop the replay."""
        self.inner.close()


def scan_latencies(
    chunks: list[dict[str, np.ndarray]],
    updates: list[tuple[float, int, int]],
    scan_wall: dict[float, float],
) -> np.ndarray:
    """Latency [ms] per scan: first arrival (epoch ms) of an update (arrival, chunk index,
    point count) holding the scan's last point, minus the scan's wall stamp (epoch s)."""
    scan_t = np.array(sorted(scan_wall))
    scan_w = np.array([scan_wall[t] for t in scan_t]) * 1000.0
    # Each scan is owned by the chunk holding its last point (a later chunk wins when a
    # scan is split across two).
    owner: dict[int, tuple[int, int]] = {}
    for ci, chunk in enumerate(chunks):
        k = np.searchsorted(scan_t, chunk["t"], side="right") - 1
        uniq, first_rev = np.unique(k[::-1], return_index=True)
        for scan, idx in zip(uniq.tolist(), (len(k) - 1 - first_rev).tolist(), strict=True):
            owner[scan] = (ci, idx)
    by_chunk: dict[int, list[tuple[int, int]]] = {}
    for scan, (ci, idx) in owner.items():
        by_chunk.setdefault(ci, []).append((idx, scan))
    delivered: dict[int, float] = {}
    for arrival, ci, n in sorted(updates):
        for idx, scan in by_chunk.get(ci, []):
            if idx < n and scan not in delivered:
                delivered[scan] = arrival - scan_w[scan]
    return np.array(list(delivered.values()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=300.0, help="simulated seconds")
    parser.add_argument("--chromium", default="/usr/bin/chromium")
    args = parser.parse_args()

    from playwright.sync_api import sync_playwright

    source = StampedReplay(ReplaySource(lambda: corridor_stream(args.duration + 5.0)))
    session = Session(source)  # type: ignore[arg-type]
    viewer = Viewer(session, port=0)
    viewer.start()
    frames: list[tuple[float, dict[str, int]]] = []

    def on_frame(payload: Any) -> None:
        if isinstance(payload, bytes):
            counts: dict[str, int] = {}
            for m in decode_frame(payload):
                name = m.get("name")
                if isinstance(name, str) and name.startswith("/map/chunk_"):
                    pts = (m.get("props") or m.get("updates") or {}).get("points")
                    if isinstance(pts, dict):
                        counts[name] = pts["nbytes"] // 12
            if counts:
                frames.append((time.time() * 1000.0, counts))

    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path=args.chromium, headless=True, args=CHROMIUM_ARGS
            )
            page = browser.new_page(viewport={"width": 1000, "height": 700})
            page.on("websocket", lambda ws: ws.on("framereceived", on_frame))
            page.goto(viewer.url)
            page.get_by_text("Connected").wait_for(timeout=30_000)
            session.start()
            t0 = time.monotonic()
            while time.monotonic() - t0 < args.duration + 2.0:
                page.wait_for_timeout(1000)
                if int(time.monotonic() - t0) % 30 == 0:
                    print(
                        f"{time.monotonic() - t0:.0f} s: {len(session.pipeline.map)} points",
                        file=sys.stderr,
                    )
            page.wait_for_timeout(1500)
            browser.close()
    finally:
        viewer.close()
        session.close()

    updates = [
        (arrival, int(name.rsplit("_", 1)[1]), n)
        for arrival, counts in frames
        for name, n in counts.items()
    ]
    store = session.pipeline.map
    per_chunk, length = viewer.map.layout(store.chunk_size)
    chunks = [
        {"t": c.view("t")[k * length : (k + 1) * length]}
        for c in store.chunks
        for k in range(per_chunk)
    ]
    lat = scan_latencies(chunks, updates, source.scan_wall)
    print(
        json.dumps(
            {
                "scan_to_browser_latency_ms": {
                    "p50": round(float(np.percentile(lat, 50)), 1),
                    "p95": round(float(np.percentile(lat, 95)), 1),
                    "max": round(float(lat.max()), 1),
                    "n": int(lat.size),
                },
                "keepalive_interval_ms": None,
                "points": len(store),
                "chunks": len(store.chunks),
                "duration_s": args.duration,
                "frames": len(frames),
                "notes": "keepalive not measured: no Robotino REST emulator on this branch",
            }
        )
    )


if __name__ == "__main__":
    main()
