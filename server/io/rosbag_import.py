"""ROS bags in: ``sensor_msgs/LaserScan`` and ``nav_msgs/Odometry`` to a recording.

Reads ROS 1 bags (``.bag``) and ROS 2 bags (a directory with ``metadata.yaml``, sqlite3 or
MCAP storage) with the ``rosbags`` library: no ROS installation is needed, message
definitions come from the bag itself. The recording written is this project's own MCAP
(:mod:`server.io.recording`), so ``replay``, ``export`` and the API read it like any other.

Mapping (ROS -> :mod:`server.core.events`), in the bag's log-time order (the order a
ROS node received the messages, which is the order the pipeline consumes them):

- LaserScan -> :class:`LaserScan`: ``t`` = header stamp; beam i at angle
  ``angle_min + i angle_increment`` [rad]; a range outside ``[range_min, range_max]``
  or not finite (REP 117: +-inf, NaN) becomes NaN; ``time_increment``, ``scan_time``.
- Odometry -> :class:`OdometryReading`: ``t`` = header stamp; x, y = pose position [m];
  phi = the pose quaternion's yaw; vx, vy, omega = the twist (child frame, i.e. the robot
  frame); ``seq`` = ROS 1's header seq, else a counter.
- Optionally (``heading_topic``) ``geometry_msgs/PoseStamped`` -> :class:`HeadingReading`
  (a NorthStar-like absolute pose: x, y, yaw; always ``ok``), and (``command_topic``)
  ``geometry_msgs/TwistStamped`` -> :class:`DriveCommand`.

A bag written by this project's ``ros2bag`` export (:mod:`server.io.rosbag_export`) says
so in its ``custom_data``: its parameters are then the recording's (unless ``params`` is
given) and its ``/northstar``, ``/cmd_vel`` and ``/robotino_slam/param_change``
(``std_msgs/String``, JSON ``{"t", "changes"}``: the parameter changes made during the run)
topics are read by default, so that a round trip feeds the pipeline what the original run
fed it.

Times: every stamp is taken relative to ``t0``, the whole second at or before the first
stamp read (so a bag exported from a recording, whose stamps start near 0, keeps its
times exactly to the nanosecond).

The laser mount: by default the parameters' mount (push-broom); with ``mount_from_tf`` it
is looked up in ``/tf_static`` (and the first transform of each frame on ``/tf``) from the
odometry's ``child_frame_id`` (the robot's frame, e.g. ``base_link``) to the scans'
``header.frame_id``.

Nothing is written unless the import succeeds: the recording goes to a temporary file next
to ``out``, which replaces ``out`` only at the end.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import Connection
from rosbags.rosbag1 import ReaderError as Ros1ReaderError
from rosbags.rosbag2 import ReaderError as Ros2ReaderError

from server.core.events import (
    DriveCommand,
    Event,
    HeadingReading,
    LaserScan,
    OdometryReading,
    ParamChange,
)
from server.core.params import Params
from server.io.recording import McapRecorder, RecordingError
from server.io.ros_frames import mount_from_matrix, quaternion_yaw, transform_matrix

SCAN_TYPE = "sensor_msgs/msg/LaserScan"
ODOM_TYPE = "nav_msgs/msg/Odometry"
TF_TYPE = "tf2_msgs/msg/TFMessage"
HEADING_TYPE = "geometry_msgs/msg/PoseStamped"
COMMAND_TYPE = "geometry_msgs/msg/TwistStamped"
PARAM_CHANGE_TYPE = "std_msgs/msg/String"
#: custom_data key and topics of a bag written by :mod:`server.io.rosbag_export`.
PARAMS_KEY = "robotino_slam.params"
EXPORTED_HEADING_TOPIC = "/northstar"
EXPORTED_COMMAND_TOPIC = "/cmd_vel"
EXPORTED_PARAM_TOPIC = "/robotino_slam/param_change"

#: Called with the number of messages read so far (for a progress bar).
Progress = Callable[[int], object]


class BagImportError(ValueError):
    """A bag that cannot be imported as asked (the message says why and what the bag has)."""


@dataclass
class ImportResult:
    """What an import wrote: events by kind, the mount used, the time origin ``t0`` [s]."""

    out: Path
    scans: int = 0
    odometry: int = 0
    headings: int = 0
    commands: int = 0
    t0: int = 0
    mount: dict[str, float] = field(default_factory=dict)
    topics: dict[str, str] = field(default_factory=dict)

    def summary(self) -> str:
        """Two lines for the terminal: what was written, and from which topics and mount."""
        m = self.mount
        return (
            f"{self.out}: {self.scans} scans, {self.odometry} odometry readings"
            + (f", {self.headings} headings" if self.headings else "")
            + (f", {self.commands} drive commands" if self.commands else "")
            + f" (times from t0 = {self.t0} s)\n"
            + "from "
            + ", ".join(f"{kind} {topic}" for kind, topic in self.topics.items())
            + f"; laser mount x {m['x']:.3f} y {m['y']:.3f} z {m['z']:.3f} m, roll "
            f"{m['roll']:.4f} pitch {m['pitch']:.4f} yaw {m['yaw']:.4f} rad"
        )


def bag_paths(path: Path) -> list[Path]:
    """The paths ``AnyReader`` takes: a ROS 1 ``.bag`` file or a ROS 2 bag directory."""
    path = Path(path)
    if not path.exists():
        raise BagImportError(f"no bag at {path}")
    if path.is_file() and path.suffix != ".bag":
        if path.parent.joinpath("metadata.yaml").is_file():
            return [path.parent]  # a ROS 2 bag's storage file: its directory is the bag
        raise BagImportError(
            f"{path} is neither a ROS 1 bag (*.bag) nor a ROS 2 bag directory (metadata.yaml)"
        )
    return [path]


def _topic_table(reader: AnyReader) -> str:
    rows = sorted({(c.topic, c.msgtype) for c in reader.connections})
    if not rows:
        return "  (the bag has no topics)"
    return "\n".join(f"  {topic}  [{msgtype}]" for topic, msgtype in rows)


def _pick(
    reader: AnyReader, topic: str | None, msgtype: str, what: str, option: str
) -> list[Connection]:
    """The connections of ``topic`` (of ``msgtype``), or of the one topic of that type."""
    conns = [c for c in reader.connections if c.msgtype == msgtype]
    if topic is not None:
        named = [c for c in reader.connections if c.topic == topic]
        if not named:
            raise BagImportError(
                f"the bag has no topic {topic!r} ({what}); it has:\n{_topic_table(reader)}"
            )
        wrong = {c.msgtype for c in named} - {msgtype}
        if wrong:
            raise BagImportError(
                f"topic {topic!r} carries {', '.join(sorted(wrong))}, not {msgtype} ({what}); "
                f"the bag has:\n{_topic_table(reader)}"
            )
        return named
    topics = sorted({c.topic for c in conns})
    if len(topics) == 1:
        return conns
    if not topics:
        raise BagImportError(
            f"the bag has no {msgtype} topic ({what}); it has:\n{_topic_table(reader)}"
        )
    raise BagImportError(
        f"the bag has several {msgtype} topics ({', '.join(topics)}): choose one with "
        f"{option}; it has:\n{_topic_table(reader)}"
    )


def _optional(reader: AnyReader, topic: str | None, msgtype: str, what: str) -> list[Connection]:
    if topic is None:
        return []
    return _pick(reader, topic, msgtype, what, "")


def _exported_params(reader: AnyReader) -> Params | None:
    """The parameters a bag of this project's ``ros2bag`` export carries, else None."""
    for r in reader.readers:
        meta = getattr(getattr(r, "storage", None), "metadata", None)  # ROS 2 bags only
        custom = getattr(meta, "custom", None) or {}
        if PARAMS_KEY in custom:
            try:
                return Params.model_validate_json(custom[PARAMS_KEY])
            except ValueError as exc:
                raise BagImportError(
                    f"the bag's recorded parameters ({PARAMS_KEY}) are invalid: "
                    f"{str(exc).splitlines()[0]}"
                ) from None
    return None


def _stamp(header: Any, t0: int = 0) -> float:
    """The header's stamp [s] after ``t0`` [whole s] (exact seconds first, then the ns)."""
    return (header.stamp.sec - t0) + header.stamp.nanosec * 1e-9


def scan_event(msg: Any, t0: int) -> LaserScan:
    """A ROS LaserScan as a :class:`LaserScan` (see the module docstring)."""
    ranges = np.asarray(msg.ranges, dtype=np.float64)
    n = ranges.size
    angles = float(msg.angle_min) + np.arange(n) * float(msg.angle_increment)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(ranges) & (ranges >= msg.range_min) & (ranges <= msg.range_max)
    ranges = np.where(ok, ranges, np.nan)
    return LaserScan(
        _stamp(msg.header, t0), angles, ranges, float(msg.time_increment), float(msg.scan_time)
    )


def odometry_event(msg: Any, t0: int, seq: int) -> OdometryReading:
    """A ROS Odometry as an :class:`OdometryReading` (see the module docstring)."""
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    v, w = msg.twist.twist.linear, msg.twist.twist.angular
    return OdometryReading(
        _stamp(msg.header, t0),
        float(p.x),
        float(p.y),
        quaternion_yaw(q.x, q.y, q.z, q.w),
        float(v.x),
        float(v.y),
        float(w.z),
        int(getattr(msg.header, "seq", seq)),
    )


def heading_event(msg: Any, t0: int) -> HeadingReading:
    """A PoseStamped as a :class:`HeadingReading` (x, y, yaw; a fix)."""
    p, q = msg.pose.position, msg.pose.orientation
    return HeadingReading(
        _stamp(msg.header, t0),
        quaternion_yaw(q.x, q.y, q.z, q.w),
        float(p.x),
        float(p.y),
        2,
        True,
    )


def command_event(msg: Any, t0: int) -> DriveCommand:
    """A TwistStamped as a :class:`DriveCommand` (robot frame)."""
    v, w = msg.twist.linear, msg.twist.angular
    return DriveCommand(_stamp(msg.header, t0), float(v.x), float(v.y), float(w.z))


#: What the bag library raises for a damaged or unreadable bag.
READ_ERRORS = (AnyReaderError, Ros1ReaderError, Ros2ReaderError)


def param_change_event(msg: Any, t0: int) -> ParamChange:
    """A ``std_msgs/String`` of JSON ``{"t", "changes"}`` as a :class:`ParamChange` (``t``
    taken after ``t0`` [s] like every stamp)."""
    doc = json.loads(msg.data)
    return ParamChange(float(doc["t"]) - t0, doc["changes"])


def _first_frames(
    reader: AnyReader, scans: list[Connection], odom: list[Connection]
) -> tuple[str | None, str | None, float]:
    """(robot frame, laser frame, first whole second of their stamps) from the first
    odometry and scan messages."""
    robot = laser = None
    first = math.inf
    for conns, kind in ((odom, "odom"), (scans, "scan")):
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            first = min(first, msg.header.stamp.sec)
            if kind == "odom":
                robot = msg.child_frame_id
            else:
                laser = msg.header.frame_id
            break
    return robot, laser, first


def tf_mount(reader: AnyReader, robot: str, laser: str) -> np.ndarray:
    """The 4x4 transform robot <- laser from the bag's tf tree (see the module docstring)."""
    tf = [c for c in reader.connections if c.msgtype == TF_TYPE]
    if not tf:
        raise BagImportError(
            f"--mount-from-tf: the bag has no {TF_TYPE} topic (/tf, /tf_static); it has:\n"
            f"{_topic_table(reader)}"
        )
    robot, laser = robot.lstrip("/"), laser.lstrip("/")
    static = [c for c in tf if c.topic == "/tf_static"]
    parents: dict[str, tuple[str, np.ndarray]] = {}
    for group in (static, [c for c in tf if c not in static]):
        if group and _mount_in(parents, robot, laser) is None:
            for conn, _, raw in reader.messages(connections=group):
                for ts in reader.deserialize(raw, conn.msgtype).transforms:
                    t, r = ts.transform.translation, ts.transform.rotation
                    parents.setdefault(
                        ts.child_frame_id.lstrip("/"),
                        (
                            ts.header.frame_id.lstrip("/"),
                            transform_matrix((t.x, t.y, t.z), (r.x, r.y, r.z, r.w)),
                        ),
                    )
                if _mount_in(parents, robot, laser) is not None:
                    break
    mount = _mount_in(parents, robot, laser)
    if mount is None:
        known = ", ".join(f"{p} -> {c}" for c, (p, _) in sorted(parents.items())) or "none"
        raise BagImportError(
            f"--mount-from-tf: no transform chain from {robot!r} (the odometry's "
            f"child_frame_id) to {laser!r} (the scans' frame_id) in the bag's tf; "
            f"transforms found: {known}"
        )
    return mount


def _mount_in(
    parents: dict[str, tuple[str, np.ndarray]], robot: str, laser: str
) -> np.ndarray | None:
    """robot <- laser when both frames reach the same root, else None."""
    to_laser, to_robot = _to_root(parents, laser), _to_root(parents, robot)
    if to_laser is None or to_robot is None or to_laser[0] != to_robot[0]:
        return None
    return np.linalg.inv(to_robot[1]) @ to_laser[1]


def _to_root(
    parents: dict[str, tuple[str, np.ndarray]], frame: str
) -> tuple[str, np.ndarray] | None:
    """(root frame, 4x4 root <- frame), following parents (None on a cycle)."""
    m, seen = np.eye(4), set()
    while frame in parents:
        if frame in seen:
            return None
        seen.add(frame)
        parent, t = parents[frame]
        m = t @ m
        frame = parent
    return frame, m


def _events(
    reader: AnyReader,
    conns: dict[str, list[Connection]],
    t0: int,
    result: ImportResult,
    progress: Progress | None,
) -> Iterator[Event]:
    kinds = {c.id: kind for kind, cs in conns.items() for c in cs}
    everything = [c for cs in conns.values() for c in cs]
    total = sum(c.msgcount for c in everything)
    seq = 0
    for i, (conn, _, raw) in enumerate(reader.messages(connections=everything)):
        msg = reader.deserialize(raw, conn.msgtype)
        kind = kinds[conn.id]
        if kind == "scan":
            result.scans += 1
            yield scan_event(msg, t0)
        elif kind == "odom":
            result.odometry += 1
            seq += 1
            yield odometry_event(msg, t0, seq)
        elif kind == "heading":
            result.headings += 1
            yield heading_event(msg, t0)
        elif kind == "params":
            yield param_change_event(msg, t0)
        else:
            result.commands += 1
            yield command_event(msg, t0)
        if progress and (i % 500 == 499 or i == total - 1):
            progress(i + 1)


def import_bag(
    bag: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    scan_topic: str | None = None,
    odom_topic: str | None = None,
    heading_topic: str | None = None,
    command_topic: str | None = None,
    mount_from_tf: bool = False,
    params: Params | None = None,
    progress: Callable[[int], Progress] | None = None,
) -> ImportResult:
    """Read ``bag`` and write the recording ``out`` (see the module docstring).

    A topic left None is the bag's one topic of that type (an error naming the choices when
    there are several). ``progress(total)``, if given, is called once with the number of
    messages to read and returns the callback that is told how many were read.
    Raises :class:`BagImportError` (nothing written) for a bag that cannot be imported.
    """
    out = Path(out)
    given_params = params is not None
    params = params or Params()
    if out.exists():
        raise BagImportError(f"{out} exists already; not overwriting it")
    try:
        reader = AnyReader(bag_paths(Path(bag)))
        reader.open()
    except (*READ_ERRORS, FileNotFoundError) as exc:
        raise BagImportError(f"cannot read the bag {bag}: {exc}") from None
    tmp = out.with_name(f".{out.name}.part")
    try:
        ours = _exported_params(reader)
        param_topic = None
        if ours is not None:
            params = params if given_params else ours
            heading_topic = heading_topic or EXPORTED_HEADING_TOPIC
            command_topic = command_topic or EXPORTED_COMMAND_TOPIC
            if any(c.topic == EXPORTED_PARAM_TOPIC for c in reader.connections):
                param_topic = EXPORTED_PARAM_TOPIC
        conns = {
            "scan": _pick(reader, scan_topic, SCAN_TYPE, "laser scans", "--scan-topic"),
            "odom": _pick(reader, odom_topic, ODOM_TYPE, "odometry", "--odom-topic"),
            "heading": _optional(reader, heading_topic, HEADING_TYPE, "headings"),
            "command": _optional(reader, command_topic, COMMAND_TYPE, "drive commands"),
            "params": _optional(reader, param_topic, PARAM_CHANGE_TYPE, "parameter changes"),
        }
        robot, laser, first = _first_frames(reader, conns["scan"], conns["odom"])
        for frame, kind in ((robot, "odom"), (laser, "scan")):
            if frame is None:
                raise BagImportError(f"the bag has no message on {conns[kind][0].topic}")
        if mount_from_tf:
            mount = mount_from_matrix(tf_mount(reader, robot, laser))
            params = params.updated({"laser": {"mount": mount.model_dump()}})
        t0 = int(first)
        result = ImportResult(
            out,
            t0=t0,
            mount=params.laser.mount.model_dump(),
            topics={k: cs[0].topic for k, cs in conns.items() if cs},
        )
        total = sum(c.msgcount for cs in conns.values() for c in cs)
        tick = progress(total) if progress else None
        tmp.unlink(missing_ok=True)
        recorder = McapRecorder(tmp, params, put_timeout_s=None, fsync=False)
        try:
            for event in _events(reader, conns, t0, result, tick):
                recorder(event)
        finally:
            counts = recorder.close()
        if counts.dropped:
            raise RecordingError(f"{counts.dropped} events were lost while writing {out}")
        os.replace(tmp, out)
        return result
    except (*READ_ERRORS, ValueError, KeyError) as exc:
        if isinstance(exc, BagImportError):
            raise
        raise BagImportError(f"cannot import {bag}: {exc}") from None
    finally:
        tmp.unlink(missing_ok=True)
        reader.close()
