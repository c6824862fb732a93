"""The viewer at building scale: what a browser holds and how fast it draws, by map size.

Run: ``python benchmarks/viewer.py [--sizes 1000000,5000000,20000000]`` (needs
/usr/bin/chromium; a few minutes).

Set-up per session: a :class:`Session` whose map is filled with a synthetic drive of the
``fiee``-sized corridor (2.4 m x 20 m, 3 m ceiling, :func:`server.sim.synthetic.
corridor_ranges` for the 513 beams of the push-broom laser at 0.40 m, 1 cm range noise)
driven back and forth at 0.2 m/s with a scan every 2 cm, as an hour of mapping the same
corridor does: 20 M points are about 39,000 scans, 780 m driven. The points go into the
session's map (``MapStore``) in scan order while the viewer runs with its default view
(5 cm voxels, 10 s at full resolution) and headless chromium (Playwright) shows the page.

Figures per session:

- ``source_points``: points in the session's map (the full-resolution map of the API);
- ``viewer_points``: points the browser holds at the end (voxels + full-resolution nodes);
- ``bytes_sent_mb``: websocket bytes the page received over the whole session [MB];
- ``browser_js_heap_mb``: the page's used JS heap at the end (CDP ``Runtime.getHeapUsage``,
  after a garbage collection) [MB]; point buffers uploaded to WebGL live outside it;
- ``frame_ms_p95``: p95 of the intervals between animation frames while the server moves
  the camera every 20 ms for 5 s (each frame must redraw every point; software WebGL).

``baseline_full_resolution`` is the 1 M session drawn as before the level of detail (every
point as full-resolution nodes): the frame time the 20 M session is compared with.
Prints one JSON object ``{"sessions": [...], "baseline_full_resolution": {...}}``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from typing import Any

import numpy as np

from server.app.session import Session
from server.app.sources.replay import ReplaySource
from server.core.mapping.projection import BeamGeometry
from server.core.params import LaserMount
from server.sim.harness import CHROMIUM, CHROMIUM_ARGS
from server.sim.synthetic import STEP_RAD, corridor_ranges
from web.viewer import Viewer

CORRIDOR_M = 20.0
SCAN_STEP_M = 0.02
BEAMS = 513
LASER_Z = 0.40
NOISE_M = 0.01
BATCH_SCANS = 200
ANGLES = (np.arange(384 - BEAMS // 2, 384 - BEAMS // 2 + BEAMS) - 384) * STEP_RAD
KEEP = np.isfinite(corridor_ranges(ANGLES, 1.2, 3.0, LASER_Z)) & (
    corridor_ranges(ANGLES, 1.2, 3.0, LASER_Z) < 4.0
)
FRAME_SCRIPT = """
async () => {
  const times = [];
  const t0 = performance.now();
  await new Promise((resolve) => {
    const step = (t) => {
      times.push(t);
      if (t - t0 < 5000) requestAnimationFrame(step); else resolve();
    };
    requestAnimationFrame(step);
  });
  const d = [];
  for (let i = 1; i < times.length; i++) d.push(times[i] - times[i - 1]);
  return d;
}
"""


def corridor_scans(points: int, seed: int = 0) -> Iterator[tuple[int, float, np.ndarray]]:
    """(scan index, x [m], ranges [m] of the beams in the window) of the back-and-forth
    drive (module docstring), ``points`` in all. Scan k is at x = triangle(k *
    SCAN_STEP_M) over the corridor's length."""
    rng = np.random.default_rng(seed)
    r0 = corridor_ranges(ANGLES, 1.2, 3.0, LASER_Z)[KEEP]
    for k in range(math.ceil(points / len(r0))):
        s = (k * SCAN_STEP_M) % (2 * CORRIDOR_M)
        x = s if s < CORRIDOR_M else 2 * CORRIDOR_M - s
        yield k, x, r0 + rng.normal(0.0, NOISE_M, size=len(r0))


def fill(session: Session, points: int) -> int:
    """Append the synthetic drive to the session's map, batch by batch; return the points
    appended."""
    geometry = BeamGeometry.of(ANGLES, LaserMount(z=LASER_Z).matrix())
    beams = np.flatnonzero(KEEP)
    scans = list(corridor_scans(points))
    for b0 in range(0, len(scans), BATCH_SCANS):
        with session.reading() as p:
            for k, x, r in scans[b0 : b0 + BATCH_SCANS]:
                pose = np.array([[x, 0.0, 0.0], [x, 0.0, 0.0]])
                p.map.append(k, k * 0.1, 0.0, geometry, beams, r, (k * 0.1, k * 0.1), pose)
        time.sleep(0.002)  # let the viewer's thread take its turn
    return len(scans) * len(beams)


def measure(points: int, full_resolution: bool, context: Any) -> dict[str, Any]:
    """One session of ``points`` (see the module docstring)."""
    session = Session(ReplaySource(lambda: iter(())), chunk_size=50_000).start()
    viewer = Viewer(session, port=0).start()
    if full_resolution:
        viewer.set_view(replace(viewer.view, full_res_s=math.inf))
    received = [0]
    page = context.new_page()
    page.on("websocket", lambda ws: ws.on("framereceived", lambda f: _count(received, f)))
    page.goto(viewer.url)
    page.get_by_text("Connected").wait_for(timeout=120_000)
    try:
        source = fill(session, points)
        deadline = time.monotonic() + 600
        while viewer.voxels.backlog and time.monotonic() < deadline:
            time.sleep(0.2)
        page.wait_for_timeout(3000)  # the last tiles and nodes go out
        panel = next(iter(viewer.panels.values()))
        cam = panel.client.camera
        centre = np.array([CORRIDOR_M / 2, 0.0, 1.0])
        mover_stop = [False]

        def move() -> None:
            a = 0.0
            while not mover_stop[0]:
                a += 0.02
                cam.position = centre + np.array([12 * math.cos(a), 12 * math.sin(a), 6.0])
                cam.look_at = centre
                time.sleep(0.02)

        mover = threading.Thread(target=move, daemon=True)
        mover.start()
        intervals = page.evaluate(FRAME_SCRIPT)
        mover_stop[0] = True
        mover.join()
        cdp = context.new_cdp_session(page)
        cdp.send("HeapProfiler.collectGarbage")
        heap = cdp.send("Runtime.getHeapUsage")["usedSize"]
        return {
            "source_points": source,
            "viewer_points": viewer.voxels.voxel_count + len(viewer.map.shown()),
            "bytes_sent_mb": round(received[0] / 1e6, 1),
            "browser_js_heap_mb": round(heap / 1e6, 1),
            "frame_ms_p95": round(float(np.percentile(intervals, 95)), 1) if intervals else None,
            "frames": len(intervals),
        }
    finally:
        page.close()
        viewer.close()
        session.close()


def _count(received: list[int], frame: Any) -> None:
    received[0] += len(frame) if isinstance(frame, bytes | str) else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1000000,5000000,20000000")
    args = ap.parse_args(argv)
    if not CHROMIUM.exists():
        print(json.dumps({"error": "needs /usr/bin/chromium"}))
        return 2
    from playwright.sync_api import sync_playwright

    sizes = [int(s) for s in args.sizes.split(",")]
    # viser prints a banner per server to stdout: this program's stdout is the one JSON object
    with contextlib.redirect_stdout(sys.stderr), sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS
        )
        context = browser.new_context(viewport={"width": 1000, "height": 700})
        sessions = [measure(n, False, context) for n in sizes]
        baseline = measure(sizes[0], True, context)
        context.close()
        browser.close()
    print(json.dumps({"sessions": sessions, "baseline_full_resolution": baseline}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
