"""Replaying recordings: exact fast replays, paced replays through a session, and export.

``replay_fast`` feeds every recorded event to a fresh :class:`server.pipeline.Pipeline`
with the recorded parameters: the same events in the same order give the live run's
trajectory and map bit for bit (the pipeline reads no clock). A partial parameter
override (``--params FILE``) re-tunes a run after mapping: it is applied on top of the
recorded parameters and again on top of every recorded :class:`ParamChange`, so the
override wins for the keys it names.

Trajectory error (when the recording holds the simulator's truth): the truth is moved
into the estimator's frame, whose origin is the robot's pose at the first odometry
reading: p_start = R(-theta0) (p - p0), theta_start = theta - theta0, with (p0, theta0)
the true pose at the first trajectory time. The EKF trajectory is compared with it at
the trajectory's own times (linear interpolation of the truth).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import tomllib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from server.events import Event, ParamChange
from server.export import MAP_FORMATS, write_map
from server.params import Params, _deep_merge
from server.pipeline import Pipeline
from server.recording import ReadStats, RecordingError, RecordingReader

#: Update the progress bar every this many events.
PROGRESS_EVERY = 2000


def load_params_file(path: str | Path) -> dict[str, Any]:
    """A partial parameter document from a TOML or JSON file (nested like Params)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ValueError(f"cannot read parameter file {path}: {exc.strerror}") from None
    try:
        data = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"parameter file {path} is not valid: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"parameter file {path} must hold a table/object of parameters")
    data = data.get("params", data)
    Params().updated(data)  # validate now: a bad file fails before any replay
    return data


def retuned(events: Iterable[Event], override: dict[str, Any] | None) -> Iterator[Event]:
    """The events with ``override`` merged on top of every ParamChange."""
    for ev in events:
        yield _retune(ev, override)


def _retune(ev: Event, override: dict[str, Any] | None) -> Event:
    if override and isinstance(ev, ParamChange):
        return ParamChange(ev.t, _deep_merge(ev.changes, override))
    return ev


def replay_params(reader: RecordingReader, override: dict[str, Any] | None) -> Params:
    """The recorded parameters (defaults if the file has none) with ``override`` applied."""
    params = reader.params or Params()
    return params.updated(override) if override else params


def trajectory_error(traj: np.ndarray, truth: np.ndarray) -> dict[str, float] | None:
    """Errors of ``traj`` (N, 4: t, x, y, theta) against ``truth`` (M, 4), see the module
    docstring: position RMS, max and final [m], heading RMS [rad]. None without overlap."""
    if len(traj) == 0 or len(truth) < 2:
        return None
    tt = truth[:, 0]
    traj = traj[(traj[:, 0] >= tt[0]) & (traj[:, 0] <= tt[-1])]
    if len(traj) == 0:
        return None
    x = np.interp(traj[:, 0], tt, truth[:, 1])
    y = np.interp(traj[:, 0], tt, truth[:, 2])
    h = np.interp(traj[:, 0], tt, np.unwrap(truth[:, 3]))
    # the rigid motion that takes the true pose at the first trajectory time onto the
    # estimate's first pose (normally 0, 0, 0): rotation a, then translation
    a = traj[0, 3] - h[0]
    c, s = math.cos(a), math.sin(a)
    dx, dy = x - x[0], y - y[0]
    xs, ys = traj[0, 1] + c * dx - s * dy, traj[0, 2] + s * dx + c * dy
    dist = np.hypot(traj[:, 1] - xs, traj[:, 2] - ys)
    eh = np.angle(np.exp(1j * (traj[:, 3] - (h + a))))
    return {
        "position_rms_m": float(np.sqrt(np.mean(dist**2))),
        "position_max_m": float(dist.max()),
        "position_final_m": float(dist[-1]),
        "heading_rms_rad": float(np.sqrt(np.mean(eh**2))),
    }


@dataclass
class ReplayResult:
    """A finished replay: the pipeline (map, trajectories), what was read, the truth."""

    pipeline: Pipeline
    stats: ReadStats
    wall_s: float
    truth: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    exported: int | None = None  # points written by export_recording

    def figures(self) -> dict[str, Any]:
        """The final figures printed by ``robotino-slam replay``."""
        p = self.pipeline
        traj = p.trajectory.array
        duration = float(traj[-1, 0] - traj[0, 0]) if len(traj) > 1 else 0.0
        pose = p.pose
        return {
            "events": p.counts.events,
            "scans": p.counts.scans,
            "points": len(p.map),
            "duration_s": round(duration, 3),
            "final_pose": {"x": float(pose[0]), "y": float(pose[1]), "theta": float(pose[2])},
            "trajectory_error": trajectory_error(traj, self.truth),
            "wall_s": round(self.wall_s, 3),
            "realtime_factor": round(duration / self.wall_s, 1) if self.wall_s > 0 else None,
            "truncated": self.stats.truncated,
            "read": self.stats.summary(),
        }


def _bar(total: int, desc: str, enabled: bool) -> tqdm:
    return tqdm(
        total=total, desc=desc, unit="B", unit_scale=True, file=sys.stderr, disable=not enabled
    )


def replay_fast(
    path: str | Path,
    params_override: dict[str, Any] | None = None,
    progress: bool = False,
) -> ReplayResult:
    """Replay the recording at ``path`` through a fresh Pipeline as fast as possible."""
    reader = RecordingReader(path)
    pipeline = Pipeline(replay_params(reader, params_override))
    truth: list[tuple[float, float, float, float]] = []
    step = pipeline.step
    t0 = time.perf_counter()
    with _bar(reader.stats.file_bytes, f"replay {Path(path).name}", progress) as bar:
        n = 0
        for kind, item in reader.items():
            if kind == "event":
                step(_retune(item, params_override))
                n += 1
                if n % PROGRESS_EVERY == 0:
                    bar.update(reader.stats.bytes_read - bar.n)
            else:
                truth.append(item)
        pipeline.flush()
        bar.update(bar.total - bar.n)
    wall = time.perf_counter() - t0
    return ReplayResult(pipeline, reader.stats, wall, np.array(truth, dtype=float).reshape(-1, 4))


def replay_events_factory(
    path: str | Path, params_override: dict[str, Any] | None = None
) -> Callable[[], Iterator[Event]]:
    """A ReplaySource factory: the recording's events (re-tuned), read afresh each call."""
    return lambda: retuned(RecordingReader(path).events(), params_override)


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


def _override(args: argparse.Namespace) -> dict[str, Any] | None:
    return load_params_file(args.params) if getattr(args, "params", None) else None


def main_replay(args: argparse.Namespace) -> int:
    """``robotino-slam replay FILE [--viewer] [--speed X | --fast] [--params FILE]``."""
    try:
        override = _override(args)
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
    from server.session import Session
    from server.sources.replay import ReplaySource

    reader = RecordingReader(args.file)
    speed = None if args.fast else args.speed
    source = ReplaySource(replay_events_factory(args.file, override), speed, label=args.file.name)
    session = Session(source, replay_params(reader, override))
    viewer = None
    if args.viewer:
        try:
            from web.viewer import Viewer
        except ImportError:
            print("robotino-slam replay: the viewer is not part of this build", file=sys.stderr)
            return 2
        session.start()
        viewer = Viewer(session, host=args.host, port=args.viewer_port).start()
        print(f"Viewer: http://{args.host}:{args.viewer_port}  (Ctrl-C ends)", flush=True)
    else:
        session.start()
    t0 = time.perf_counter()
    try:
        with _bar(reader.stats.file_bytes, f"replay {args.file.name}", not args.json) as bar:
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


def export_recording(
    path: str | Path,
    fmt: str,
    out: str | Path,
    voxel_m: float | None = None,
    params_override: dict[str, Any] | None = None,
    progress: bool = False,
) -> ReplayResult:
    """Replay ``path`` fast, then write its map to ``out`` in ``fmt`` (see export.py)."""
    if fmt not in MAP_FORMATS:
        raise ValueError(f"unknown map format {fmt!r}; choose one of {', '.join(MAP_FORMATS)}")
    result = replay_fast(path, params_override, progress=progress)
    store = result.pipeline.map
    with (
        open(out, "wb") as f,
        tqdm(
            total=len(store),
            desc=f"export {fmt}",
            unit="pt",
            unit_scale=True,
            file=sys.stderr,
            disable=not progress,
        ) as bar,
    ):
        result.exported = write_map(store, fmt, f, voxel_m=voxel_m, progress=bar.update)
    return result


def main_export(args: argparse.Namespace) -> int:
    """``robotino-slam export FILE.mcap --format ply|pcd|las|csv --out PATH [--voxel M]``."""
    try:
        result = export_recording(
            args.file, args.format, args.out, args.voxel, _override(args), progress=True
        )
    except (ValueError, RecordingError) as exc:
        print(f"robotino-slam export: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"robotino-slam export: cannot write {args.out}: {exc.strerror}", file=sys.stderr)
        return 1
    print(
        f"{args.out}: {result.exported} of {len(result.pipeline.map)} map points "
        f"({args.format}); {result.stats.summary()}"
    )
    return 0
