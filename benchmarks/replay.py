"""Replay throughput: the shipped sample and a synthetic one-hour recording.

Prints one JSON object:

- ``sample_realtime_factor``: recorded seconds per wall second of ``replay --fast`` of
  recordings/sample_corridor.mcap (null when the sample is absent);
- ``hour_realtime_factor``: the same for a one-hour recording built here from
  server.sim.synthetic.corridor_stream (36,000 scans of 513 beams, odometry, IR and NorthStar
  at 10 Hz), target >= 200; ``hour_pipeline_only_factor`` is the pipeline alone on the
  same events held in memory (the ceiling for any replay) and ``hour_read_only_factor``
  reading and decoding the file without the pipeline;
- ``peak_rss_mb``: the peak resident memory of the process that ran the hour replay;
- ``record_us_per_event``: what recording costs the session thread per event (the call
  only enqueues); ``write_s`` and ``writer_events_per_s``: the writer thread encoding the
  hour as fast as it can (live runs produce about 40 events/s); ``hour_file_mb``.

Each replay runs in its own child process so that its peak memory is its own. The pipeline
runs in the ``increment`` mode without the smoother (:data:`FILTER_ONLY`, the configuration
these figures were first measured in; ``pipeline.py`` and ``smoother.py`` measure ``slam``
and the smoother).
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "recordings" / "sample_corridor.mcap"
HOUR_S = 3600.0
#: The parameters of every replay and pipeline run here (see the module docstring).
FILTER_ONLY = {"ekf": {"mode": "increment"}, "smoother": {"enabled": False}}


def child(kind: str, path: str) -> None:
    """Run one measurement in this (child) process; print its JSON."""
    sys.path.insert(0, str(ROOT))
    from server.core.params import Params
    from server.core.pipeline import Pipeline
    from server.io.recording import RecordingReader
    from server.io.replay import replay_fast
    from server.sim.synthetic import corridor_stream

    if kind == "replay":
        result = replay_fast(path, FILTER_ONLY)
        fig = result.figures()
        out = {"duration_s": fig["duration_s"], "wall_s": result.wall_s, "points": fig["points"]}
    elif kind == "read":
        t0 = time.perf_counter()
        n = sum(1 for _ in RecordingReader(path).events())
        out = {"wall_s": time.perf_counter() - t0, "events": n}
    else:  # the pipeline alone
        events = list(corridor_stream(HOUR_S))
        p = Pipeline(Params().updated(FILTER_ONLY))
        t0 = time.perf_counter()
        for ev in events:
            p.step(ev)
        p.flush()
        out = {"wall_s": time.perf_counter() - t0}
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(out))


def run_child(kind: str, path: Path | str) -> dict:
    res = subprocess.run(
        [sys.executable, __file__, "--child", kind, str(path)],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    )
    return json.loads(res.stdout)


def build_hour(path: Path) -> tuple[float, float]:
    """Record the synthetic hour as fast as the writer thread goes; (session-thread cost of
    one recorder call [us] while the queue has room, total write time [s])."""
    sys.path.insert(0, str(ROOT))
    from server.io.recording import McapRecorder
    from server.sim.synthetic import corridor_stream

    burst = list(corridor_stream(100.0))  # 4,000 events: they fit in the queue
    with McapRecorder(Path(path).with_suffix(".burst.mcap")) as rec:
        t0 = time.perf_counter()
        for ev in burst:
            rec(ev)
        call_us = (time.perf_counter() - t0) / len(burst) * 1e6
    rec = McapRecorder(path, put_timeout_s=None)  # offline: wait for the writer, drop nothing
    t0 = time.perf_counter()
    for ev in corridor_stream(HOUR_S):
        rec(ev)
    counts = rec.close()
    if counts.dropped:
        raise RuntimeError(f"the hour recording dropped {counts.dropped} events")
    return call_us, time.perf_counter() - t0


def main() -> None:
    out: dict = {}
    if SAMPLE.is_file():
        s = run_child("replay", SAMPLE)
        out["sample_realtime_factor"] = round(s["duration_s"] / s["wall_s"], 1)
        out["sample_points"] = s["points"]
    else:
        out["sample_realtime_factor"] = None
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "hour.mcap"
        us, write_s = build_hour(path)
        out["record_us_per_event"] = round(us, 2)
        out["write_s"] = round(write_s, 1)
        out["writer_events_per_s"] = round(4 * 10 * HOUR_S / write_s)
        out["hour_file_mb"] = round(path.stat().st_size / 1e6, 1)
        h = run_child("replay", path)
        out["hour_realtime_factor"] = round(h["duration_s"] / h["wall_s"], 1)
        out["peak_rss_mb"] = round(h["peak_rss_mb"], 1)
        out["hour_points"] = h["points"]
        r = run_child("read", path)
        out["hour_read_only_factor"] = round(HOUR_S / r["wall_s"], 1)
    p = run_child("pipeline", "-")
    out["hour_pipeline_only_factor"] = round(HOUR_S / p["wall_s"], 1)
    print(json.dumps(out))


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--child":
        child(sys.argv[2], sys.argv[3])
    else:
        main()
