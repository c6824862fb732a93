"""Replaying recordings: exact fast replays, paced replays through a session, and export.

``replay_fast`` feeds every recorded event to a fresh :class:`server.core.pipeline.Pipeline`
with the recorded parameters: the same events in the same order give the live run's
trajectory and map bit for bit (the pipeline reads no clock).

Parameters (:func:`replay_override`): a live session re-tunes its whole run when an
estimation parameter changes (:mod:`server.app.retune`), so what it ends with is every
event run with the estimation sections in force at its end
(:data:`server.core.params.ESTIMATION_SECTIONS`); navigation changes steer from when they
were made. A replay does the same: those sections, and a partial parameter override
(``--params FILE``) on top, are merged on top of the recorded parameters and again on top
of every recorded :class:`ParamChange`, so they hold over the whole run and the override
wins for the keys it names. A recording without estimation changes replays as recorded.

Trajectory error (when the recording holds the simulator's truth): the truth is moved
into the estimator's frame, whose origin is the robot's pose at the first odometry
reading: p_start = R(-theta0) (p - p0), theta_start = theta - theta0, with (p0, theta0)
the true pose at the first trajectory time. The EKF trajectory is compared with it at
the trajectory's own times (linear interpolation of the truth).
"""

from __future__ import annotations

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

from drivers.angles import wrap_angle
from server.core.events import Event, ParamChange
from server.core.params import Params, _deep_merge, estimation_override
from server.core.pipeline import Pipeline
from server.io.export import GRID_FORMAT, MAP_FORMATS, PLAN_FORMATS, MapSnapshot, write_map
from server.io.occupancy_grid import (
    RESOLUTION_M,
    UNKNOWN,
    Z_MAX_M,
    Z_MIN_M,
    check_band,
    write_grid_files,
)
from server.io.recording import ReadStats, RecordingReader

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


def replay_override(reader: RecordingReader, override: dict[str, Any] | None) -> dict[str, Any]:
    """What a replay merges on top of the recorded parameters and of every recorded change
    (see the module docstring): the estimation sections in force at the end of the
    recording, with ``override`` on top (one pass over the recorded changes)."""
    params = reader.params or Params()
    for change in reader.param_changes():
        params = params.updated(change.changes)
    return _deep_merge(estimation_override(params), override or {})


def replay_params(reader: RecordingReader, override: dict[str, Any] | None) -> Params:
    """The parameters a replay starts with: the recorded ones (defaults if the file has
    none) with :func:`replay_override` applied."""
    return (reader.params or Params()).updated(replay_override(reader, override))


def start_aligned_trajectory_error(traj: np.ndarray, truth: np.ndarray) -> dict[str, float] | None:
    """Errors of ``traj`` (N, 4: t, x, y, theta) against ``truth`` (M, 4), the truth
    interpolated to the trajectory's times and moved rigidly onto its first pose (see the
    module docstring): position RMS, max and final [m], heading RMS [rad]. None without
    overlap."""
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
    eh = wrap_angle(traj[:, 3] - (h + a))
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
            "trajectory_error": start_aligned_trajectory_error(traj, self.truth),
            "wall_s": round(self.wall_s, 3),
            "realtime_factor": round(duration / self.wall_s, 1) if self.wall_s > 0 else None,
            "truncated": self.stats.truncated,
            "read": self.stats.summary(),
        }


def progress_bar(total: int, desc: str, enabled: bool, unit: str = "B") -> tqdm:
    """A tqdm bar on stderr; when ``enabled`` it shows only on a terminal (quiet when stderr
    is piped or redirected), otherwise never."""
    return tqdm(
        total=total,
        desc=desc,
        unit=unit,
        unit_scale=True,
        file=sys.stderr,
        disable=None if enabled else True,
    )


def replay_fast(
    path: str | Path,
    params_override: dict[str, Any] | None = None,
    progress: bool = False,
    on_event: Callable[[Event, Pipeline], object] | None = None,
) -> ReplayResult:
    """Replay the recording at ``path`` through a fresh Pipeline as fast as possible.

    ``on_event(event, pipeline)`` is called after each event is stepped (an exporter that
    writes the events as they are consumed, with the pose they produced; the map is left
    behind the smoother until the end, :meth:`Pipeline.catch_up`)."""
    reader = RecordingReader(path)
    override = replay_override(reader, params_override)
    pipeline = Pipeline((reader.params or Params()).updated(override))
    pipeline.catch_up(True)  # the map is read after the end: the same map, sooner
    truth: list[tuple[float, float, float, float]] = []
    step = pipeline.step
    t0 = time.perf_counter()
    with progress_bar(reader.stats.file_bytes, f"replay {Path(path).name}", progress) as bar:
        n = 0
        for kind, item in reader.items():
            if kind == "event":
                event = _retune(item, override)
                step(event)
                if on_event is not None:
                    on_event(event, pipeline)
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
    """A ReplaySource factory: the recording's events (re-tuned by :func:`replay_override`),
    read afresh each call."""
    override = replay_override(RecordingReader(path), params_override)
    return lambda: retuned(RecordingReader(path).events(), override)


def export_recording(
    path: str | Path,
    fmt: str,
    out: str | Path,
    voxel_m: float | None = None,
    params_override: dict[str, Any] | None = None,
    progress: bool = False,
    band: tuple[float, float] = (Z_MIN_M, Z_MAX_M),
    resolution: float = RESOLUTION_M,
) -> ReplayResult:
    """Replay ``path`` fast, then write its map to ``out`` in ``fmt`` (see export.py).

    ``grid``: ``out`` is a directory that receives map.pgm and map.yaml of the height
    ``band`` (z_min, z_max) [m] at ``resolution`` [m]; ``exported`` is then the number of
    cells known (free or occupied). ``svg``/``dxf``: ``exported`` is the number of walls."""
    formats = (*MAP_FORMATS, GRID_FORMAT, *PLAN_FORMATS)
    if fmt not in formats:
        raise ValueError(f"unknown export format {fmt!r}; choose one of {', '.join(formats)}")
    if fmt == GRID_FORMAT:
        check_band(band[0], band[1], resolution)
    result = replay_fast(path, params_override, progress=progress)
    p = result.pipeline
    if fmt == GRID_FORMAT:
        grid = MapSnapshot.of(p, with_landmarks=False).grid(band[0], band[1], resolution)
        write_grid_files(grid, out)
        result.exported = int((grid.cells != UNKNOWN).sum())
    elif fmt in PLAN_FORMATS:
        snapshot = MapSnapshot.of(p)
        with open(out, "wb") as f:
            snapshot.write_plan(fmt, f)
        result.exported = len(snapshot.landmarks.walls)
    else:
        store = p.map
        with (
            open(out, "wb") as f,
            progress_bar(len(store), f"export {fmt}", progress, "pt") as bar,
        ):
            result.exported = write_map(store, fmt, f, voxel_m=voxel_m, progress=bar.update)
    return result
