"""Live-viewing latency: from a laser scan's time stamp to its points reaching a browser.

Run: ``python benchmarks/live.py [--duration 300] [--viewport 1000x700]`` (takes about
duration + 30 s; needs /usr/bin/chromium).

Set-up: a session replays the synthetic corridor drive (:func:`server.sim.synthetic.
corridor_stream`, 513 beams at 10 Hz, about 5,100 points a second) in real time for
``--duration`` seconds (default 300: about 1.5 M points, more than the 1 M required), the
viewer serves it, and Debian's chromium (headless, via Playwright) shows the page the
whole time.

Method:

- *Scan time stamp.* The replay emits each event when its own time stamp comes due
  (wall = start + (t - t_first) / speed), so the wall time at which the source hands a
  :class:`LaserScan` to the session *is* the scan's time stamp on the wall clock; a thin
  wrapper around the replay source records it (``time.time()``) per scan.
- *Arrival in the browser* (``scan_to_browser_latency_ms``). viser's client receives the
  websocket in a Web Worker, which decodes each frame and posts the decoded batch of
  messages to the page. An init script (:data:`ARRIVAL_SCRIPT`) starts that worker with
  :data:`WORKER_PRELUDE` in front of viser's code: the prelude stamps every websocket
  frame when it arrives (``performance.timeOrigin + performance.now()``, epoch ms, the
  clock of ``time.time()`` on this machine) and attaches the stamp, in order, to the
  batch decoded from that frame; the page side reads the map-node messages of each batch
  (node name, point count = float32 xyz bytes / 12).
- *Applied in the page* (``scan_to_page_latency_ms``): the same batches stamped when the
  page's main thread takes them from the worker, just before viser applies them to the
  scene. Under software WebGL (headless chromium on a CPU-only machine) the main thread
  is busy drawing every point, so this one measures the renderer more than the viewer.
- *Server side* (``scan_to_send_latency_ms``): the viewer's ``MapLayer.apply`` is wrapped
  to stamp when each node update was queued (the pipeline's wait plus the viewer's
  update period); the rest of the browser figure is transport and decoding.
- *Per scan.* After the run, each point's beam time (the map's ``t`` field) gives its
  scan; a scan's latency is the arrival of the first chunk update that contains its last
  point, minus the scan's time stamp. This includes the pipeline waiting for odometry to
  cover the scan (up to one odometry period, 100 ms), the viewer's update period and
  the transport.

- *Keep-alive* (``keepalive_interval_ms``). In the same process, while the browser is
  connected and the map grows, a :class:`drivers.robotino_rest.RobotinoClient` drives
  the simulated robot (``drivers.sim.rig_process``: the robot and its REST emulator in a
  process of their own, as a robot is a computer of its own), the owner refreshing a slow
  rotation every 0.2 s as the session does; the intervals are those between the commands
  *the robot received* (target max <= 150 ms; the robot stops past 200 ms).

Prints one JSON object: ``scan_to_browser_latency_ms`` {p50, p95, max, n} (target p95
<= 250 ms), ``scan_to_send_latency_ms`` and ``scan_to_page_latency_ms`` {p50, p95, max},
``keepalive_interval_ms`` {p50, p99, max, n} at the robot (target max <= 150 ms), and
where its gaps come from: ``keepalive_sent_interval_ms`` between the keep-alive's own
sends and ``keepalive_delivery_ms`` from a send to its arrival at the robot {p50, p99,
max}; ``points``, ``chunks``, ``duration_s``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import threading
import time
from collections.abc import Sequence

import numpy as np

from drivers.robotino_rest import RobotinoClient
from drivers.sim.rig_process import RigProcess
from server.app.session import Session
from server.app.sources import Clock, DeviceStatus, Emit
from server.app.sources.replay import ReplaySource
from server.core.events import DriveCommand, Event, LaserScan
from server.sim.harness import CHROMIUM_ARGS
from server.sim.synthetic import corridor_stream
from web.scene import NodeUpdate
from web.viewer import Viewer

#: Runs first in the viser worker: stamps each websocket frame on arrival and hands the
#: stamp, in order, with the batch of messages decoded from that frame to the page.
WORKER_PRELUDE = """
const __rx = [];
const __NativeWebSocket = self.WebSocket;
self.WebSocket = class extends __NativeWebSocket {
  constructor(...args) {
    super(...args);
    this.addEventListener("message", () => __rx.push(performance.timeOrigin + performance.now()));
  }
};
const __post = self.postMessage.bind(self);
self.postMessage = (data, transfer) => {
  if (data && data.type === "message_batch") data.__rx = __rx.shift();
  return __post(data, transfer);
};
"""

ARRIVAL_SCRIPT = """
(() => {
  window.__mapArrivals = [];
  const PRELUDE = __PRELUDE__;
  const NativeWorker = window.Worker;
  window.Worker = function (url, options) {
    const load = options && options.type === "module"
      ? `import ${JSON.stringify(String(url))};`
      : `importScripts(${JSON.stringify(String(url))});`;
    const blob = new Blob([PRELUDE + load], { type: "text/javascript" });
    return new NativeWorker(URL.createObjectURL(blob), options);
  };
  window.Worker.prototype = NativeWorker.prototype;
  const desc = Object.getOwnPropertyDescriptor(NativeWorker.prototype, "onmessage");
  Object.defineProperty(NativeWorker.prototype, "onmessage", {
    configurable: true,
    get() { return desc.get.call(this); },
    set(handler) {
      desc.set.call(this, function (event) {
        const d = event.data;
        if (d && d.type === "message_batch") {
          const page = performance.timeOrigin + performance.now();
          for (const m of d.messages) {
            if (typeof m.name === "string" && m.name.startsWith("/map/chunk_")) {
              const pts = (m.props || m.updates || {}).points;
              if (pts && pts.byteLength !== undefined) {
                window.__mapArrivals.push([d.__rx ?? page, page, m.name, pts.byteLength / 12]);
              }
            }
          }
        }
        return handler.call(this, event);
      });
    },
  });
})();
""".replace("__PRELUDE__", json.dumps(WORKER_PRELUDE))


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
    def battery_voltage(self) -> float | None:
        """A replay has no battery."""
        return self.inner.battery_voltage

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


def _stats(ms: np.ndarray) -> dict[str, float]:
    return {
        "p50": round(float(np.percentile(ms, 50)), 1),
        "p99": round(float(np.percentile(ms, 99)), 1),
        "max": round(float(ms.max()), 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=300.0, help="simulated seconds")
    parser.add_argument("--chromium", default="/usr/bin/chromium")
    parser.add_argument("--viewport", default="1000x700", help="page size WxH [px]")
    args = parser.parse_args()

    from playwright.sync_api import sync_playwright

    source = StampedReplay(ReplaySource(lambda: corridor_stream(args.duration + 5.0)))
    session = Session(source)  # type: ignore[arg-type]
    viewer = Viewer(session, port=0)
    # viser prints a banner to stdout: this program's stdout is the one JSON object
    with contextlib.redirect_stdout(sys.stderr):
        viewer.start()
    sent: list[tuple[float, int, int]] = []
    apply = viewer.map.apply

    def stamped_apply(changed: list[NodeUpdate], drop: Sequence[int] = ()) -> None:
        apply(changed, drop)
        now = time.time() * 1000.0
        sent.extend((now, u.node, len(u.xyz)) for u in changed)

    viewer.map.apply = stamped_apply  # type: ignore[method-assign]
    rig = RigProcess().start()
    robot = RobotinoClient(rig.info["url"])
    robot.start_keepalive()
    driving = threading.Event()

    def owner() -> None:  # refreshes the command like the session thread does
        while not driving.wait(0.2):
            robot.set_velocity(0.0, 0.0, 0.3)

    threading.Thread(target=owner, daemon=True).start()

    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path=args.chromium, headless=True, args=CHROMIUM_ARGS
            )
            width, height = (int(v) for v in args.viewport.split("x"))
            page = browser.new_page(viewport={"width": width, "height": height})
            page.add_init_script(ARRIVAL_SCRIPT)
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
            arrivals = page.evaluate("window.__mapArrivals")
            browser.close()
    finally:
        driving.set()
        sends = robot.keepalive_send_times()
        robot.close()
        received = [c.t for c in rig.received_commands() if c.omega != 0.0]
        rig.close()
        with contextlib.redirect_stdout(sys.stderr):  # viser's "Server stopped"
            viewer.close()
        session.close()
    ka = np.diff(received) * 1000.0
    sends = sends[(sends >= received[0]) & (sends <= received[-1])]
    # each arrival's delay after the latest send before it (the client keeps its last
    # 4,096 send times: arrivals before those are left out)
    recv = np.asarray(received)
    recv = recv[recv >= sends[0]]
    delivery = (recv - sends[np.searchsorted(sends, recv, side="right") - 1]) * 1000.0

    updates = [(rx, int(name.rsplit("_", 1)[1]), int(n)) for rx, _, name, n in arrivals]
    in_page = [(pg, int(name.rsplit("_", 1)[1]), int(n)) for _, pg, name, n in arrivals]
    store = session.pipeline.map
    per_chunk, length = viewer.map.layout(store.chunk_size)
    chunks = [
        {"t": c.project(k * length, (k + 1) * length).t}
        for c in store.chunks
        for k in range(per_chunk)
    ]
    lat = scan_latencies(chunks, updates, source.scan_wall)
    lat_sent = scan_latencies(chunks, sent, source.scan_wall)
    lat_page = scan_latencies(chunks, in_page, source.scan_wall)
    if lat.size == 0:
        raise SystemExit("no map update reached the browser")
    print(
        json.dumps(
            {
                "scan_to_browser_latency_ms": {
                    "p50": round(float(np.percentile(lat, 50)), 1),
                    "p95": round(float(np.percentile(lat, 95)), 1),
                    "max": round(float(lat.max()), 1),
                    "n": int(lat.size),
                },
                "scan_to_send_latency_ms": {
                    "p50": round(float(np.percentile(lat_sent, 50)), 1),
                    "p95": round(float(np.percentile(lat_sent, 95)), 1),
                    "max": round(float(lat_sent.max()), 1),
                },
                "scan_to_page_latency_ms": {
                    "p50": round(float(np.percentile(lat_page, 50)), 1),
                    "p95": round(float(np.percentile(lat_page, 95)), 1),
                    "max": round(float(lat_page.max()), 1),
                },
                "keepalive_interval_ms": {
                    "p50": round(float(np.percentile(ka, 50)), 1),
                    "p99": round(float(np.percentile(ka, 99)), 1),
                    "max": round(float(ka.max()), 1),
                    "n": int(ka.size),
                },
                "keepalive_sent_interval_ms": _stats(np.diff(sends) * 1000.0),
                "keepalive_delivery_ms": _stats(delivery),
                "points": len(store),
                "chunks": len(store.chunks),
                "duration_s": args.duration,
                "viewport": args.viewport,
                "browser_updates": len(updates),
            }
        )
    )


if __name__ == "__main__":
    main()
