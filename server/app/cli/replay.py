"""``robotino-slam replay FILE [--viewer] [--speed X | --fast] [--params FILE]``."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from server.app.runner import start_viewer
from server.app.session import Session
from server.app.sources.replay import ReplaySource
from server.io.recording import ReadStats, RecordingError, RecordingReader
from server.io.replay import (
    ReplayResult,
    load_params_file,
    progress_bar,
    replay_events_factory,
    replay_fast,
    replay_params,
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``replay``."""
    p = sub.add_parser(
        "replay",
        help="feed a recording through the pipeline (exactly, or paced, or in the viewer)",
        description="Replay an MCAP recording with its recorded parameters (re-tune with "
        "--params) and print the final figures: scans, points, final pose and, for "
        "simulated recordings, the trajectory error against the truth.",
    )
    p.add_argument("file", type=Path, help="the .mcap recording")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0, help="times real time (default 1)")
    pace.add_argument("--fast", action="store_true", help="as fast as possible")
    p.add_argument("--viewer", action="store_true", help="watch it in the browser viewer")
    p.add_argument("--params", type=Path, help="TOML/JSON file of parameters to change")
    p.add_argument("--host", default="127.0.0.1", help="viewer address")
    p.add_argument("--viewer-port", type=int, default=8080, help="viewer port")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=main)


def _print_figures(fig: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(fig))
        return
    pose = fig["final_pose"]
    print(f"read:        {fig['read']}")
    print(f"scans:       {fig['scans']}   points: {fig['points']}   events: {fig['events']}")
    print(f"final pose:  x={pose['x']:.3f} m  y={pose['y']:.3f} m  theta={pose['theta']:.4f} rad")
    err = fig["trajectory_error"]
    if err:
        print(
            f"vs truth:    position RMS {err['position_rms_m']:.3f} m, max "
            f"{err['position_max_m']:.3f} m, final {err['position_final_m']:.3f} m; "
            f"heading RMS {math.degrees(err['heading_rms_rad']):.2f} deg"
        )
    print(
        f"replayed:    {fig['duration_s']:.1f} s of recording in {fig['wall_s']:.2f} s "
        f"({fig['realtime_factor']}x real time)"
    )


def params_override(args: argparse.Namespace) -> dict[str, Any] | None:
    return load_params_file(args.params) if getattr(args, "params", None) else None


def main(args: argparse.Namespace) -> int:
    """``robotino-slam replay FILE [--viewer] [--speed X | --fast] [--params FILE]``."""
    try:
        override = params_override(args)
        if args.fast and not args.viewer:
            result = replay_fast(args.file, override, progress=not args.json)
            _print_figures(result.figures(), args.json)
            return 0
        return _replay_paced(args, override)
    except (ValueError, RecordingError) as exc:
        print(f"robotino-slam replay: {exc}", file=sys.stderr)
        return 2


def _replay_paced(args: argparse.Namespace, override: dict[str, Any] | None) -> int:
    """Replay through a Session and ReplaySource (at ``--speed``, optionally viewed)."""
    reader = RecordingReader(args.file)
    speed = None if args.fast else args.speed
    source = ReplaySource(replay_events_factory(args.file, override), speed, label=args.file.name)
    session = Session(source, replay_params(reader, override))
    viewer = None
    if args.viewer:
        session.start()
        times = [e.t for e in reader.events()]
        span = (times[0], times[-1]) if times else (0.0, 0.0)
        viewer = start_viewer(
            session,
            args.host,
            args.viewer_port,
            replay=source,
            replay_span=span,
            truth=reader.truth(),
        )
        print(f"Viewer: http://{args.host}:{args.viewer_port}  (Ctrl-C ends)", flush=True)
    else:
        session.start()
    t0 = time.perf_counter()
    try:
        with progress_bar(
            reader.stats.file_bytes, f"replay {args.file.name}", not args.json
        ) as bar:
            while viewer is not None or not source.finished:
                time.sleep(0.1)
                bar.set_postfix_str(f"{source.replayed} events", refresh=True)
            bar.update(bar.total - bar.n)
        deadline = time.monotonic() + 5.0
        while session.backlog and time.monotonic() < deadline:
            time.sleep(0.02)
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
        if viewer is not None:
            viewer.close()
    session.pipeline.flush()
    stats = ReadStats(events=source.replayed, file_bytes=reader.stats.file_bytes)
    fig = ReplayResult(session.pipeline, stats, time.perf_counter() - t0).figures()
    _print_figures(fig, args.json)
    return 0
