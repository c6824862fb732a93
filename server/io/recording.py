"""Recordings: every pipeline event (and, in simulation, the true pose) in an MCAP file.

File layout (MCAP, JSON message encoding, JSON schemas, zstd chunks)::

    metadata "robotino_slam"   format version, start time, the Params in force (JSON)
    /scan          foxglove.LaserScan      LaserScan       (frame base_link)
    /odometry      robotino_slam.OdometryReading
    /drive_command robotino_slam.DriveCommand
    /ir            robotino_slam.IrReading
    /bumper        robotino_slam.BumperReading
    /northstar     robotino_slam.HeadingReading
    /param_change  robotino_slam.ParamChange
    /pose          foxglove.PoseInFrame    the EKF pose after each odometry (optional)
    /tf            foxglove.FrameTransform world -> base_link from the EKF pose (optional)
    /truth/pose    foxglove.PoseInFrame    the simulator's true pose (simulation only)

Laser scans use Foxglove's LaserScan field names (``timestamp``, ``frame_id``, ``pose``,
``start_angle``, ``end_angle``, ``ranges``, ``intensities``): ``pose`` is the laser mount
in the robot frame, so with ``/tf`` Foxglove or Lichtblick draws every scan where it was
taken. Our own fields ride along: ``t`` (the event time [s] as a float, exact),
``time_increment``, ``scan_time`` and, when the beam angles are not exactly
``np.linspace(start_angle, end_angle, n)``, either ``first_step``/``angle_step`` (angles
``np.arange(first_step, first_step + n) * angle_step``, the URG's own step grid) or the
full ``angles`` list.

Exactness: every float is written with ``repr`` (JSON numbers round-trip bit for bit).
JSON has no NaN or infinity. In a numeric array (``ranges``, ``angles``, ``distances_m``)
such a value is written as 0.0, a number every schema accepts, and its index is listed in
``<array>_nonfinite`` (``{"nan": [i, ...], "inf": [...], "-inf": [...]}``): a range of 0 is
below any laser's minimum, the "no return" of the URG's error codes and of the Robotino's
``/data/scan0``, and Foxglove draws it at the sensor, not as a wall. A scalar of our own
(``t``, ``theta``, ...) is ``null`` for NaN, ``"inf"``/``"-inf"``.
:func:`read_events` gives back events equal to the recorded ones.

Time: each message's MCAP log time (and a Foxglove ``timestamp``) is the wall-clock time
the recording started plus the event's time since the first event (:class:`LogClock`), so
other tools show the date of the run; the pipeline reads the exact event time ``t``.
Format 1 files (nulls in arrays, log times from 0, a schema per topic) still read.

Crash safety: the writer thread closes a chunk every ``chunk_bytes`` of messages or
``chunk_seconds`` of wall time, writes it, flushes and fsyncs the file. A file cut by
kill -9 or power loss keeps every complete chunk; :class:`RecordingReader` reads up to the
last one and says how much it read (``truncated``, ``error``). Memory is bounded: one open
chunk plus a small index entry per closed chunk.
"""

from __future__ import annotations

import json
import math
import os
import queue
import struct
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from server.core.events import (
    BumperReading,
    DriveCommand,
    Event,
    HeadingReading,
    IrReading,
    LaserScan,
    OdometryReading,
    ParamChange,
)
from server.core.params import LaserMount, Params

#: 2: numbers only in numeric arrays (``*_nonfinite``), wall-clock log times, each schema
#: once, ``required`` lists; format 1 (null and "inf" in arrays, log times from 0) still reads.
FORMAT_VERSION = "2"
METADATA_NAME = "robotino_slam"
#: Largest record the reader accepts [bytes]; a bigger length is a damaged tail.
RECORD_LIMIT = 256 * 2**20
#: The Hokuyo URG step [rad] (360 deg / 1024), tried first for compact beam angles.
URG_STEP_RAD = 2 * math.pi / 1024


class RecordingError(RuntimeError):
    """A recording that cannot be written or read (the message says which file and why)."""


class RecordingExistsError(RecordingError):
    """The file to record to exists already (a recorder never overwrites one)."""


# -- schemas ---------------------------------------------------------------------------------
#: A scalar of our own: a JSON number, or what JSON cannot hold (null: NaN, "inf", "-inf").
_NUM = {
    "anyOf": [{"type": "number"}, {"type": "null"}, {"enum": ["inf", "-inf"]}],
    "description": 'a number; null stands for NaN, "inf"/"-inf" for the infinities',
}
_FINITE = {"type": "number"}
_TIME = {
    "type": "object",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
    "required": ["sec", "nsec"],
}
_VEC3 = {"type": "object", "properties": dict.fromkeys("xyz", _FINITE), "required": list("xyz")}
_QUAT = {"type": "object", "properties": dict.fromkeys("xyzw", _FINITE), "required": list("xyzw")}
_POSE = {
    "type": "object",
    "properties": {"position": _VEC3, "orientation": _QUAT},
    "required": ["position", "orientation"],
}
_INDICES = {"type": "array", "items": {"type": "integer", "minimum": 0}}
#: Where a numeric array held values JSON cannot: their indices, by value (see _array).
_NONFINITE = {
    "type": "object",
    "description": "indices of the array's NaN and infinite values (written there as 0.0)",
    "properties": {"nan": _INDICES, "inf": _INDICES, "-inf": _INDICES},
    "additionalProperties": False,
}
_ARRAY = {"type": "array", "items": _FINITE}


def _obj(title: str, props: dict[str, Any], optional: tuple[str, ...] = ()) -> dict[str, Any]:
    """An object schema: every property required except ``optional``."""
    return {
        "title": title,
        "type": "object",
        "properties": props,
        "required": [k for k in props if k not in optional],
    }


SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.LaserScan": _obj(
        "foxglove.LaserScan",
        {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "pose": _POSE,
            "start_angle": _FINITE,
            "end_angle": _FINITE,
            "ranges": _ARRAY,
            "intensities": _ARRAY,
            "ranges_nonfinite": _NONFINITE,
            "t": _NUM,
            "time_increment": _NUM,
            "scan_time": _NUM,
            "first_step": {"type": "integer"},
            "angle_step": _FINITE,
            "angles": _ARRAY,
            "angles_nonfinite": _NONFINITE,
        },
        optional=("ranges_nonfinite", "first_step", "angle_step", "angles", "angles_nonfinite"),
    ),
    "foxglove.PoseInFrame": _obj(
        "foxglove.PoseInFrame",
        {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "pose": _POSE,
            "t": _NUM,
            "theta": _NUM,
        },
    ),
    "foxglove.FrameTransform": _obj(
        "foxglove.FrameTransform",
        {
            "timestamp": _TIME,
            "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"},
            "translation": _VEC3,
            "rotation": _QUAT,
        },
    ),
    "robotino_slam.OdometryReading": _obj(
        "robotino_slam.OdometryReading",
        {
            **dict.fromkeys(("t", "x", "y", "phi", "vx", "vy", "omega"), _NUM),
            "seq": {"type": "integer"},
        },
    ),
    "robotino_slam.DriveCommand": _obj(
        "robotino_slam.DriveCommand", dict.fromkeys(("t", "vx", "vy", "omega"), _NUM)
    ),
    "robotino_slam.IrReading": _obj(
        "robotino_slam.IrReading",
        {
            "t": _NUM,
            "distances_m": {**_ARRAY, "minItems": 9, "maxItems": 9},
            "distances_m_nonfinite": _NONFINITE,
        },
        optional=("distances_m_nonfinite",),
    ),
    "robotino_slam.BumperReading": _obj(
        "robotino_slam.BumperReading", {"t": _NUM, "pressed": {"type": "boolean"}}
    ),
    "robotino_slam.HeadingReading": _obj(
        "robotino_slam.HeadingReading",
        {
            **dict.fromkeys(("t", "theta", "x", "y"), _NUM),
            "spots_visible": {"type": "integer"},
            "ok": {"type": "boolean"},
        },
    ),
    "robotino_slam.ParamChange": _obj(
        "robotino_slam.ParamChange", {"t": _NUM, "changes": {"type": "object"}}
    ),
}

#: topic -> schema name
TOPICS: dict[str, str] = {
    "/scan": "foxglove.LaserScan",
    "/odometry": "robotino_slam.OdometryReading",
    "/drive_command": "robotino_slam.DriveCommand",
    "/ir": "robotino_slam.IrReading",
    "/bumper": "robotino_slam.BumperReading",
    "/northstar": "robotino_slam.HeadingReading",
    "/param_change": "robotino_slam.ParamChange",
    "/pose": "foxglove.PoseInFrame",
    "/tf": "foxglove.FrameTransform",
    "/truth/pose": "foxglove.PoseInFrame",
}


# -- encoding --------------------------------------------------------------------------------
def _num(x: float) -> float | str | None:
    """A float as JSON: itself when finite, None for NaN, "inf"/"-inf"."""
    x = float(x)
    if math.isfinite(x):
        return x
    return None if math.isnan(x) else ("inf" if x > 0 else "-inf")


def _float(v: float | str | None) -> float:
    """The inverse of :func:`_num`."""
    return math.nan if v is None else float(v)


def _array(name: str, a: np.ndarray | tuple[float, ...]) -> dict[str, Any]:
    """A float array as JSON numbers only: ``{name: [...]}``, where every NaN or infinite
    value is written as 0.0 and its index listed in ``{name}_nonfinite`` by value (present
    only when there is one). For ranges 0.0 is below any laser's minimum: no return, as
    the Robotino's own ``/data/scan0`` and the URG's error codes say it."""
    a = np.asarray(a, dtype=float)
    bad = ~np.isfinite(a)
    if not bad.any():
        return {name: a.tolist()}
    where = {
        "nan": np.flatnonzero(np.isnan(a)),
        "inf": np.flatnonzero(a == np.inf),
        "-inf": np.flatnonzero(a == -np.inf),
    }
    return {
        name: np.where(bad, 0.0, a).tolist(),
        f"{name}_nonfinite": {k: v.tolist() for k, v in where.items() if v.size},
    }


_NONFINITE_VALUES = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}


def _unarray(doc: dict[str, Any], name: str) -> np.ndarray:
    """The inverse of :func:`_array`; also reads format 1, which had null and "inf" items."""
    a = np.array(doc[name], dtype=float)
    for key, indices in doc.get(f"{name}_nonfinite", {}).items():
        a[np.asarray(indices, dtype=np.intp)] = _NONFINITE_VALUES[key]
    return a


def _stamp(ns: int) -> dict[str, int]:
    """A Foxglove Time of a log time [ns since the Unix epoch]."""
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


class LogClock:
    """MCAP log times of event times: the run's wall-clock start plus the event's time.

    log_time [ns] = ``start_ns`` + round((t - t0) * 1e9), where t0 [s] is the first event
    time seen (source clocks start anywhere: monotonic seconds live, 0 in simulation), and
    ``start_ns`` the wall-clock time [ns since the Unix epoch] the recording started.
    Never below 0; a non-finite t gets ``start_ns``. Only the log times and the Foxglove
    ``timestamp`` fields use it; the event times travel exactly in the messages' ``t``.
    """

    def __init__(self, start_ns: int) -> None:
        self.start_ns = start_ns
        self.t0: float | None = None

    def ns(self, t: float) -> int:
        """The log time [ns] of event time ``t`` [s]."""
        if not math.isfinite(t):
            return self.start_ns
        if self.t0 is None:
            self.t0 = t
        return max(0, self.start_ns + round((t - self.t0) * 1e9))


def _yaw_quat(theta: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(theta / 2), "w": math.cos(theta / 2)}


def _mount_pose(m: LaserMount) -> dict[str, Any]:
    """The mount as a Foxglove Pose; q = qz(yaw) qy(pitch) qx(roll)."""
    cr, sr = math.cos(m.roll / 2), math.sin(m.roll / 2)
    cp, sp = math.cos(m.pitch / 2), math.sin(m.pitch / 2)
    cy, sy = math.cos(m.yaw / 2), math.sin(m.yaw / 2)
    q = {
        "w": cy * cp * cr + sy * sp * sr,
        "x": cy * cp * sr - sy * sp * cr,
        "y": cy * sp * cr + sy * cp * sr,
        "z": sy * cp * cr - cy * sp * sr,
    }
    return {"position": {"x": m.x, "y": m.y, "z": m.z}, "orientation": q}


def pose_message(stamp_ns: int, t: float, x: float, y: float, theta: float) -> dict[str, Any]:
    """The ``/pose`` (and ``/truth/pose``) document: a Foxglove PoseInFrame in frame
    ``world`` stamped ``stamp_ns``, plus the event time ``t`` [s] and the heading ``theta``
    [rad] as plain numbers (a plot cannot read a yaw out of the quaternion)."""
    return {
        "timestamp": _stamp(stamp_ns),
        "frame_id": "world",
        "pose": {"position": {"x": x, "y": y, "z": 0.0}, "orientation": _yaw_quat(theta)},
        "t": _num(t),
        "theta": _num(theta),
    }


def _angle_fields(angles: np.ndarray) -> dict[str, Any]:
    """The fewest fields that give back ``angles`` exactly (see the module docstring)."""
    n = angles.size
    if n < 2 or np.array_equal(np.linspace(angles[0], angles[-1], n), angles):
        return {}
    if np.isfinite(angles).all():
        first = round(float(angles[0]) / URG_STEP_RAD)
        if np.array_equal(np.arange(first, first + n) * URG_STEP_RAD, angles):
            return {"first_step": first, "angle_step": URG_STEP_RAD}
    return _array("angles", angles)


def _finite_or_zero(x: float) -> float:
    return float(x) if math.isfinite(x) else 0.0


def encode_event(event: Event, mount: LaserMount, stamp_ns: int) -> tuple[str, dict[str, Any]]:
    """(topic, JSON document) of one event; ``mount`` is the laser pose for scans,
    ``stamp_ns`` their Foxglove ``timestamp`` [ns since the Unix epoch]."""
    match event:
        case LaserScan():
            a = event.angles
            doc = {
                "timestamp": _stamp(stamp_ns),
                "frame_id": "base_link",
                "pose": _mount_pose(mount),
                "start_angle": _finite_or_zero(a[0]) if a.size else 0.0,
                "end_angle": _finite_or_zero(a[-1]) if a.size else 0.0,
                **_array("ranges", event.ranges_m),
                "intensities": [],
                "t": _num(event.t),
                "time_increment": _num(event.time_increment),
                "scan_time": _num(event.scan_time),
            }
            doc.update(_angle_fields(a))
            return "/scan", doc
        case OdometryReading():
            doc = {k: _num(getattr(event, k)) for k in ("t", "x", "y", "phi", "vx", "vy", "omega")}
            doc["seq"] = int(event.seq)
            return "/odometry", doc
        case DriveCommand():
            return "/drive_command", {
                k: _num(getattr(event, k)) for k in ("t", "vx", "vy", "omega")
            }
        case IrReading():
            return "/ir", {"t": _num(event.t), **_array("distances_m", event.distances_m)}
        case BumperReading():
            return "/bumper", {"t": _num(event.t), "pressed": bool(event.pressed)}
        case HeadingReading():
            doc = {k: _num(getattr(event, k)) for k in ("t", "theta", "x", "y")}
            doc.update(spots_visible=int(event.spots_visible), ok=bool(event.ok))
            return "/northstar", doc
        case ParamChange():
            return "/param_change", {"t": _num(event.t), "changes": event.changes}
    raise RecordingError(f"cannot record {type(event).__name__}: not a pipeline event")


#: Beam angles already built, by the fields that describe them (one per reader).
AngleCache = dict[tuple[Any, ...], np.ndarray]


def _scan_angles(doc: dict[str, Any], n: int, cache: AngleCache) -> np.ndarray:
    if "angles" in doc:
        return _unarray(doc, "angles")
    if "first_step" in doc:
        key: tuple[Any, ...] = ("s", doc["first_step"], doc["angle_step"], n)
    else:
        key = ("l", doc["start_angle"], doc["end_angle"], n)
    cached = cache.get(key)
    if cached is None:
        if key[0] == "s":
            cached = np.arange(key[1], key[1] + n) * key[2]
        else:
            cached = np.linspace(key[1], key[2], n) if n > 1 else np.full(n, key[1], dtype=float)
        if len(cache) < 64:
            cache[key] = cached
    return cached.copy()


def decode_event(topic: str, doc: dict[str, Any], angles: AngleCache | None = None) -> Event:
    """The event a ``(topic, document)`` pair from :func:`encode_event` stands for.

    ``angles``: a cache of scan angles to reuse across the messages of one file.
    """
    f = _float
    match topic:
        case "/scan":
            ranges = _unarray(doc, "ranges")
            return LaserScan(
                f(doc["t"]),
                _scan_angles(doc, ranges.size, {} if angles is None else angles),
                ranges,
                f(doc["time_increment"]),
                f(doc["scan_time"]),
            )
        case "/odometry":
            vals = [f(doc[k]) for k in ("t", "x", "y", "phi", "vx", "vy", "omega")]
            return OdometryReading(*vals, int(doc["seq"]))
        case "/drive_command":
            return DriveCommand(*(f(doc[k]) for k in ("t", "vx", "vy", "omega")))
        case "/ir":
            d = _unarray(doc, "distances_m").tolist()  # NaN as math.nan, as the sources give it
            return IrReading(f(doc["t"]), tuple(math.nan if v != v else v for v in d))
        case "/bumper":
            return BumperReading(f(doc["t"]), bool(doc["pressed"]))
        case "/northstar":
            return HeadingReading(
                *(f(doc[k]) for k in ("t", "theta", "x", "y")),
                int(doc["spots_visible"]),
                bool(doc["ok"]),
            )
        case "/param_change":
            return ParamChange(f(doc["t"]), doc["changes"])
    raise RecordingError(f"topic {topic!r} carries no pipeline event")


# -- writing ---------------------------------------------------------------------------------
@dataclass
class RecorderCounts:
    """What a recorder has written (``dropped``: events lost to a full queue, normally 0)."""

    events: int = 0
    truth: int = 0
    poses: int = 0
    chunks: int = 0
    dropped: int = 0
    blocked: int = 0
    #: EKF or true poses not written because a coordinate was not finite (a diverged EKF)
    nonfinite_poses: int = 0
    by_topic: dict[str, int] = field(default_factory=dict)


_STOP = object()


class McapRecorder:
    """Records events to ``path``; a :data:`server.app.session.Recorder` (call it with events).

    ``params`` are the parameters in force when recording starts (stored as metadata, so
    a replay uses them). ``pipeline``: when set (any object with ``.trajectory``), the EKF
    pose after each odometry event is recorded on ``/pose`` and ``/tf``; the call must
    then come from the thread that steps that pipeline (the session thread does).

    Calls only enqueue (a few microseconds); the writer thread encodes and writes. When
    the queue (``queue_size`` items) is full a call blocks up to ``put_timeout_s`` (None:
    as long as it takes, for offline writers) before it drops the item and counts it in
    ``counts.dropped``; so are items given after :meth:`close` or after a write failure
    (which :meth:`close` then raises). Calls never raise into the caller's thread.
    ``write_truth`` may be called from any thread.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        params: Params | None = None,
        *,
        pipeline: Any = None,
        chunk_bytes: int = 256 * 1024,
        chunk_seconds: float = 1.0,
        queue_size: int = 8192,
        put_timeout_s: float | None = 1.0,
        fsync: bool = True,
    ) -> None:
        self.path = Path(path)
        self.params = params or Params()
        self.pipeline = pipeline
        self.counts = RecorderCounts()
        self._mount = self.params.laser.mount
        self._chunk_bytes = chunk_bytes
        self._chunk_seconds = chunk_seconds
        self._put_timeout = put_timeout_s
        self._fsync = fsync
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=queue_size)
        self._closed = False
        self._error: BaseException | None = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "xb")  # noqa: SIM115 - closed by the writer thread
        except FileExistsError:
            raise RecordingExistsError(f"cannot create recording {self.path}: it exists") from None
        except OSError as exc:
            raise RecordingError(f"cannot create recording {self.path}: {exc}") from None
        self._writer = Writer(
            self._file,
            chunk_size=2**62,  # chunks are closed here, by size and by age
            compression=CompressionType.ZSTD,
        )
        start_ns = time.time_ns()
        self._clock = LogClock(start_ns)
        self._writer.start(profile="", library="robotino-slam")
        self._writer.add_metadata(
            METADATA_NAME,
            {
                "format_version": FORMAT_VERSION,
                "started_utc": datetime.fromtimestamp(start_ns / 1e9, UTC).isoformat(),
                "params": self.params.model_dump_json(),
            },
        )
        self._file.flush()
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    # -- producer side (any thread) ------------------------------------------------------
    def __call__(self, event: Event) -> None:
        """Record one pipeline event."""
        pose = None
        if self.pipeline is not None and isinstance(event, OdometryReading):
            traj = self.pipeline.trajectory
            if len(traj):
                pose = tuple(float(v) for v in traj.array[-1])
        self._put(("event", event))
        if pose is not None:
            self._put(("pose", pose))

    def write_truth(self, t: float, x: float, y: float, theta: float) -> None:
        """Record the simulator's TRUE pose at time ``t`` [s] (world frame, m, rad)."""
        self._put(("truth", (float(t), float(x), float(y), float(theta))))

    def _put(self, item: Any) -> None:
        if self._closed:  # closed, or the writer failed: counted, never raised into the
            self.counts.dropped += 1  # session thread (close() reports a writer failure)
            return
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.counts.blocked += 1
            try:
                self._queue.put(item, timeout=self._put_timeout)
            except queue.Full:
                self.counts.dropped += 1

    def close(self) -> RecorderCounts:
        """Write what is queued, the summary and the footer; close the file."""
        if not self._closed:
            self._closed = True
            self._queue.put(_STOP)
            self._thread.join()
        if self._error is not None:
            raise RecordingError(f"writing {self.path} failed: {self._error}") from self._error
        return self.counts

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the writer thread ---------------------------------------------------------------
    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            name = TOPICS[topic]
            sid = self._schemas.get(name)
            if sid is None:  # each schema once, shared by its topics
                sid = self._writer.register_schema(
                    name, "jsonschema", json.dumps(SCHEMAS[name]).encode()
                )
                self._schemas[name] = sid
            cid = self._writer.register_channel(topic, "json", sid)
            self._channels[topic] = cid
        return cid

    def _write(self, topic: str, ns: int, doc: dict[str, Any]) -> int:
        data = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()
        self._writer.add_message(self._channel(topic), ns, data, ns)
        self.counts.by_topic[topic] = self.counts.by_topic.get(topic, 0) + 1
        return len(data)

    def _item(self, kind: str, item: Any) -> int:
        if kind == "event":
            if isinstance(item, ParamChange):
                self.params = self.params.updated(item.changes)
                self._mount = self.params.laser.mount
            ns = self._clock.ns(item.t)
            topic, doc = encode_event(item, self._mount, ns)
            self.counts.events += 1
            return self._write(topic, ns, doc)
        t, x, y, th = item
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(th)):
            self.counts.nonfinite_poses += 1  # Foxglove's poses are numbers: nothing to draw
            return 0
        ns = self._clock.ns(t)
        if kind == "truth":
            self.counts.truth += 1
            return self._write("/truth/pose", ns, pose_message(ns, t, x, y, th))
        self.counts.poses += 1
        n = self._write("/pose", ns, pose_message(ns, t, x, y, th))
        tf = {
            "timestamp": _stamp(ns),
            "parent_frame_id": "world",
            "child_frame_id": "base_link",
            "translation": {"x": x, "y": y, "z": 0.0},
            "rotation": _yaw_quat(th),
        }
        return n + self._write("/tf", ns, tf)

    def _flush_chunk(self) -> None:
        self._writer.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self.counts.chunks += 1

    def _run(self) -> None:
        pending = 0
        opened = time.monotonic()
        try:
            while True:
                timeout = max(0.0, self._chunk_seconds - (time.monotonic() - opened))
                try:
                    item = self._queue.get(timeout=timeout if pending else None)
                except queue.Empty:
                    item = None
                if item is _STOP:
                    break
                if item is not None:
                    if not pending:
                        opened = time.monotonic()
                    pending += self._item(*item)
                aged = time.monotonic() - opened >= self._chunk_seconds
                if pending and (pending >= self._chunk_bytes or aged):
                    self._flush_chunk()
                    pending = 0
        except BaseException as exc:  # reported by close(); later items are counted lost
            self._error = exc
            self._closed = True
            while True:
                try:
                    if self._queue.get_nowait() is not _STOP:
                        self.counts.dropped += 1
                except queue.Empty:
                    break
        finally:
            try:
                if self._error is None:
                    if pending:
                        self.counts.chunks += 1
                    self._writer.finish()
                    self._file.flush()
                    if self._fsync:
                        os.fsync(self._file.fileno())
            finally:
                self._file.close()


# -- reading ---------------------------------------------------------------------------------
@dataclass
class ReadStats:
    """How much of a file was read: ``truncated`` when it ended before its footer (a cut
    recording); ``error`` says what stopped the reader; ``bytes_read`` of ``file_bytes``."""

    messages: int = 0
    events: int = 0
    truth: int = 0
    truncated: bool = False
    error: str = ""
    bytes_read: int = 0
    file_bytes: int = 0

    def summary(self) -> str:
        """One line for the terminal."""
        s = f"{self.events} events, {self.truth} truth poses"
        if self.truncated:
            s += (
                f"; the file is cut short ({self.error}): read {self.bytes_read} of "
                f"{self.file_bytes} bytes, up to the last complete chunk"
            )
        return s


class _CountingFile:
    """A read-only file that remembers the offset after the last complete record."""

    def __init__(self, path: Path) -> None:
        self._f = open(path, "rb")  # noqa: SIM115 - closed by RecordingReader
        self.pos = 0

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        self.pos += len(data)
        return data

    def close(self) -> None:
        self._f.close()


class RecordingReader:
    """Reads a recording in file order (the order the pipeline consumed the events).

    ``params`` are the recorded parameters (None in a file without them);
    ``stats`` fills in as you iterate. A truncated or damaged tail ends iteration
    quietly; ``stats.truncated``/``stats.error`` then say so.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise RecordingError(f"no recording at {self.path}")
        self.metadata: dict[str, str] = {}
        self.params: Params | None = None
        self.stats = ReadStats(file_bytes=self.path.stat().st_size)
        self._read_header()

    def _read_header(self) -> None:
        """Read up to the metadata record (written first) without decoding chunks."""
        f = _CountingFile(self.path)
        try:
            reader = StreamReader(f, emit_chunks=True, record_size_limit=RECORD_LIMIT)
            for rec in reader.records:
                if isinstance(rec, Metadata) and rec.name == METADATA_NAME:
                    self.metadata = dict(rec.metadata)
                    break
                if not isinstance(rec, Metadata) and type(rec).__name__ != "Header":
                    break
        except (McapError, struct.error, zstandard.ZstdError, ValueError) as exc:
            if f.pos <= 8:
                raise RecordingError(f"{self.path} is not an MCAP recording: {exc}") from None
        finally:
            f.close()
        if "params" in self.metadata:
            try:
                self.params = Params.model_validate_json(self.metadata["params"])
            except ValueError as exc:  # pydantic's ValidationError is a ValueError
                raise RecordingError(
                    f"{self.path}: the recorded parameters are damaged or invalid: "
                    f"{str(exc).splitlines()[0]}"
                ) from None

    def messages(
        self, topics: frozenset[str] | None = None
    ) -> Iterator[tuple[str, dict[str, Any]]]:
        """(topic, JSON document) of every message (of ``topics`` only, if given: the others
        are not decoded), in file order."""
        self.stats = ReadStats(file_bytes=self.stats.file_bytes)
        f = _CountingFile(self.path)
        names: dict[int, str] = {}
        try:
            reader = StreamReader(
                f, emit_chunks=False, validate_crcs=True, record_size_limit=RECORD_LIMIT
            )
            records = reader.records
            while True:
                try:
                    rec = next(records)
                except StopIteration:
                    break
                except (McapError, struct.error, zstandard.ZstdError, ValueError) as exc:
                    self.stats.truncated = True
                    self.stats.error = (
                        f"{type(exc).__name__}: {exc}" if str(exc) else (type(exc).__name__)
                    )
                    break
                self.stats.bytes_read = f.pos
                if isinstance(rec, Message):
                    topic = names.get(rec.channel_id)
                    if topic is None or (topics is not None and topic not in topics):
                        continue
                    self.stats.messages += 1
                    yield topic, orjson.loads(rec.data)  # ~5x json's speed, same values
                elif isinstance(rec, Channel):
                    names[rec.id] = rec.topic
        finally:
            f.close()

    def items(self) -> Iterator[tuple[str, Any]]:
        """("event", Event) and ("truth", (t, x, y, theta)) in file order."""
        angles: AngleCache = {}
        for topic, doc in self.messages():
            if topic == "/truth/pose":
                self.stats.truth += 1
                p = doc["pose"]["position"]
                yield "truth", (_float(doc["t"]), p["x"], p["y"], _float(doc["theta"]))
            elif topic in ("/pose", "/tf"):
                continue
            else:
                self.stats.events += 1
                yield "event", decode_event(topic, doc, angles)

    def param_changes(self) -> Iterator[ParamChange]:
        """The recorded parameter changes, in order (no other message is decoded)."""
        for topic, doc in self.messages(frozenset({"/param_change"})):
            event = decode_event(topic, doc)
            assert isinstance(event, ParamChange)
            yield event

    def events(self) -> Iterator[Event]:
        """The recorded pipeline events, exactly as consumed, in order."""
        for kind, item in self.items():
            if kind == "event":
                yield item

    def truth(self) -> np.ndarray:
        """The true poses (N, 4: t [s], x, y [m], theta [rad]); (0, 4) outside simulation."""
        rows = [item for kind, item in self.items() if kind == "truth"]
        return np.array(rows, dtype=float).reshape(-1, 4)

    def ekf_poses(self) -> np.ndarray:
        """The live run's recorded EKF poses (N, 4), if it recorded them."""
        rows = []
        for topic, doc in self.messages():
            if topic == "/pose":
                p = doc["pose"]["position"]
                rows.append((_float(doc["t"]), p["x"], p["y"], _float(doc["theta"])))
        return np.array(rows, dtype=float).reshape(-1, 4)


def read_events(path: str | os.PathLike[str]) -> Iterator[Event]:
    """The events of the recording at ``path``, in order (stops at a truncated tail)."""
    return RecordingReader(path).events()
