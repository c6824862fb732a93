"""ROS bags out: a recording as a ROS 2 bag (MCAP storage, CDR), with the final map.

The recording is replayed fast through the pipeline and every event is written as it is
consumed, with the pose it produced. Frames (REP 105): ``map`` (the pipeline's world frame,
whose origin is the start pose) -> ``odom`` (the robot's raw odometry frame) ->
``base_link`` (the robot) -> ``laser``. Topics:

=================  =========================  ============================================
``/scan``          sensor_msgs/LaserScan       frame ``laser``; ranges float32, NaN where
                                               the laser returned nothing valid;
                                               range_min/max the URG-04LX's 0.02-5.6 m
``/odom``          nav_msgs/Odometry           frame ``odom``, child ``base_link``: raw x, y,
                                               phi; twist vx, vy, omega (robot frame)
``/tf``            tf2_msgs/TFMessage          ``odom -> base_link`` (raw odometry) and
                                               ``map -> odom`` (EKF pose (+) raw^-1) after
                                               each odometry reading
``/tf_static``     tf2_msgs/TFMessage          ``base_link -> laser``: the laser mount
``/northstar``     geometry_msgs/PoseStamped   NorthStar fixes, frame ``northstar`` (x, y,
                                               heading in the sensor's own frame)
``/cmd_vel``       geometry_msgs/TwistStamped  the drive commands, frame ``base_link``
``/robotino_slam/  std_msgs/String             the parameter changes made during the run,
param_change``                                 JSON ``{"t", "changes"}``
``/map``           sensor_msgs/PointCloud2     the final map once, frame ``map``: fields
                                               x y z (float32), scan (uint32), t (float64),
                                               range (float32); 28 bytes a point (the
                                               message holds a copy of the map)
=================  =========================  ============================================

A parameter change that moves the laser mount writes ``/tf_static`` again.

Header stamps are the event times (``t`` [s] -> nanoseconds); the bag's log times keep the
order the pipeline consumed the events (a stamp, raised by 1 ns where needed to stay
increasing), so an import (:mod:`server.io.rosbag_import`) feeds them back in that order.

Round trip (export, import, replay): the map agrees to float32 precision, not bit for bit:
ROS stores ranges, angles, the time increment as float32 and times as integer
nanoseconds. IR and bumper readings (which steer, never map) are not exported.

The bag is written into a temporary directory beside ``out`` and renamed at the end: a
failed export leaves nothing.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
from rosbags.typesys import Stores, get_typestore

from server.core.events import (
    DriveCommand,
    Event,
    HeadingReading,
    LaserScan,
    OdometryReading,
    ParamChange,
)
from server.core.params import LaserMount
from server.core.pipeline import Pipeline
from server.io.export import VERTEX_DTYPE, map_vertices
from server.io.recording import RecordingReader
from server.io.replay import ReplayResult, replay_fast, replay_params
from server.io.ros_frames import matrix_quaternion, yaw_quaternion
from server.io.rosbag_import import (
    EXPORTED_COMMAND_TOPIC,
    EXPORTED_HEADING_TOPIC,
    EXPORTED_PARAM_TOPIC,
    PARAM_CHANGE_TYPE,
    PARAMS_KEY,
)

#: The URG-04LX's measuring range [m], written as every scan's range_min / range_max.
RANGE_MIN_M = 0.02
RANGE_MAX_M = 5.6
#: topic -> ROS 2 message type of the bag.
TOPICS = {
    "/scan": "sensor_msgs/msg/LaserScan",
    "/odom": "nav_msgs/msg/Odometry",
    "/tf": "tf2_msgs/msg/TFMessage",
    "/tf_static": "tf2_msgs/msg/TFMessage",
    EXPORTED_HEADING_TOPIC: "geometry_msgs/msg/PoseStamped",
    EXPORTED_COMMAND_TOPIC: "geometry_msgs/msg/TwistStamped",
    EXPORTED_PARAM_TOPIC: PARAM_CHANGE_TYPE,
    "/map": "sensor_msgs/msg/PointCloud2",
}
_FOREVER = QosTime(0x7FFFFFFF, 0xFFFFFFFF)  # rclcpp's "infinite" duration
#: /tf_static and /map are latched (tf2's static broadcaster QoS): a late subscriber of
#: ``ros2 bag play`` still gets them.
LATCHED = Qos(
    QosHistory.KEEP_LAST,
    1,
    QosReliability.RELIABLE,
    QosDurability.TRANSIENT_LOCAL,
    _FOREVER,
    _FOREVER,
    QosLiveliness.AUTOMATIC,
    _FOREVER,
    False,
)
_POINT_TYPES = {"<f4": 7, "<u4": 6, "<f8": 8}  # sensor_msgs/PointField FLOAT32, UINT32, FLOAT64


def stamp_ns(t: float) -> int:
    """Nanoseconds of event time ``t`` [s] (clamped at 0: ROS times are unsigned)."""
    return max(0, round(t * 1e9)) if math.isfinite(t) else 0


@dataclass
class BagCounts:
    """Messages written per topic."""

    by_topic: dict[str, int]


class _BagWriter:
    """Builds and writes the messages of one bag (see the module docstring)."""

    def __init__(self, writer: Writer, mount: LaserMount) -> None:
        self.ts = get_typestore(Stores.ROS2_HUMBLE)
        self.writer = writer
        self.conns = {
            topic: writer.add_connection(
                topic,
                msgtype,
                typestore=self.ts,
                offered_qos_profiles=[LATCHED] if topic in ("/tf_static", "/map") else [],
            )
            for topic, msgtype in TOPICS.items()
        }
        self.counts = dict.fromkeys(TOPICS, 0)
        self.last_log = -1
        self.mount = mount
        t = self.ts.types
        self.Time, self.Header = t["builtin_interfaces/msg/Time"], t["std_msgs/msg/Header"]
        self.Vector3, self.Quaternion = (
            t["geometry_msgs/msg/Vector3"],
            t["geometry_msgs/msg/Quaternion"],
        )
        self.Point, self.Pose = t["geometry_msgs/msg/Point"], t["geometry_msgs/msg/Pose"]
        self.Twist = t["geometry_msgs/msg/Twist"]
        self.Transform = t["geometry_msgs/msg/Transform"]
        self.TransformStamped = t["geometry_msgs/msg/TransformStamped"]
        self.static_written = False

    # -- building blocks -------------------------------------------------------------------
    def header(self, ns: int, frame: str) -> Any:
        return self.Header(stamp=self.Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame)

    def quat(self, q: tuple[float, float, float, float]) -> Any:
        return self.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])

    def transform(self, ns: int, parent: str, child: str, xyz: tuple, q: tuple) -> Any:
        return self.TransformStamped(
            header=self.header(ns, parent),
            child_frame_id=child,
            transform=self.Transform(
                translation=self.Vector3(x=xyz[0], y=xyz[1], z=xyz[2]), rotation=self.quat(q)
            ),
        )

    def write(self, topic: str, ns: int, msg: Any) -> None:
        log = max(ns, self.last_log + 1)
        self.last_log = log
        data = self.ts.serialize_cdr(msg, TOPICS[topic])
        self.writer.write(self.conns[topic], log, data)
        self.counts[topic] += 1

    # -- events ----------------------------------------------------------------------------
    def on_event(self, event: Event, pipeline: Pipeline) -> None:
        ns = stamp_ns(event.t)
        if not self.static_written:
            self.write_static(ns)
        match event:
            case LaserScan():
                self.write_scan(ns, event)
            case OdometryReading():
                self.write_odometry(ns, event, pipeline.pose)
            case HeadingReading() if event.ok:
                q = self.quat(yaw_quaternion(event.theta))
                msg = self.ts.types["geometry_msgs/msg/PoseStamped"](
                    header=self.header(ns, "northstar"),
                    pose=self.Pose(position=self.Point(x=event.x, y=event.y, z=0.0), orientation=q),
                )
                self.write(EXPORTED_HEADING_TOPIC, ns, msg)
            case DriveCommand():
                msg = self.ts.types["geometry_msgs/msg/TwistStamped"](
                    header=self.header(ns, "base_link"),
                    twist=self.Twist(
                        linear=self.Vector3(x=event.vx, y=event.vy, z=0.0),
                        angular=self.Vector3(x=0.0, y=0.0, z=event.omega),
                    ),
                )
                self.write(EXPORTED_COMMAND_TOPIC, ns, msg)
            case ParamChange():
                doc = json.dumps({"t": event.t, "changes": event.changes}, allow_nan=False)
                self.write(EXPORTED_PARAM_TOPIC, ns, self.ts.types[PARAM_CHANGE_TYPE](data=doc))
                if pipeline.params.laser.mount != self.mount:
                    self.mount = pipeline.params.laser.mount
                    self.write_static(ns)

    def write_static(self, ns: int) -> None:
        m = self.mount
        q = matrix_quaternion(m.rotation())
        tf = self.transform(ns, "base_link", "laser", (m.x, m.y, m.z), q)
        self.write("/tf_static", ns, self.ts.types["tf2_msgs/msg/TFMessage"](transforms=[tf]))
        self.static_written = True

    def write_scan(self, ns: int, scan: LaserScan) -> None:
        a = scan.angles
        n = a.size
        inc = float((a[-1] - a[0]) / (n - 1)) if n > 1 else 0.0
        msg = self.ts.types["sensor_msgs/msg/LaserScan"](
            header=self.header(ns, "laser"),
            angle_min=float(a[0]) if n else 0.0,
            angle_max=float(a[-1]) if n else 0.0,
            angle_increment=inc,
            time_increment=float(scan.time_increment),
            scan_time=float(scan.scan_time),
            range_min=RANGE_MIN_M,
            range_max=RANGE_MAX_M,
            ranges=scan.ranges_m.astype(np.float32),
            intensities=np.empty(0, dtype=np.float32),
        )
        self.write("/scan", ns, msg)

    def write_odometry(self, ns: int, ev: OdometryReading, pose: np.ndarray) -> None:
        T = self.ts.types
        cov = np.zeros(36, dtype=np.float64)
        odom = T["nav_msgs/msg/Odometry"](
            header=self.header(ns, "odom"),
            child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](
                pose=self.Pose(
                    position=self.Point(x=ev.x, y=ev.y, z=0.0),
                    orientation=self.quat(yaw_quaternion(ev.phi)),
                ),
                covariance=cov,
            ),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=self.Twist(
                    linear=self.Vector3(x=ev.vx, y=ev.vy, z=0.0),
                    angular=self.Vector3(x=0.0, y=0.0, z=ev.omega),
                ),
                covariance=cov,
            ),
        )
        self.write("/odom", ns, odom)
        # map -> odom = (map -> base_link) (odom -> base_link)^-1, all planar
        x, y, th = (float(v) for v in pose)
        dth = th - ev.phi
        c, s = math.cos(dth), math.sin(dth)
        tx, ty = x - (c * ev.x - s * ev.y), y - (s * ev.x + c * ev.y)
        tfs = [
            self.transform(ns, "odom", "base_link", (ev.x, ev.y, 0.0), yaw_quaternion(ev.phi)),
            self.transform(ns, "map", "odom", (tx, ty, 0.0), yaw_quaternion(dth)),
        ]
        self.write("/tf", ns, T["tf2_msgs/msg/TFMessage"](transforms=tfs))

    def write_map(self, pipeline: Pipeline) -> None:
        v = map_vertices(pipeline.map)
        ns = max(
            self.last_log + 1,
            stamp_ns(pipeline.trajectory.last_t) if len(pipeline.trajectory) else 0,
        )
        field = self.ts.types["sensor_msgs/msg/PointField"]
        fields = [
            field(
                name=name,
                offset=VERTEX_DTYPE.fields[name][1],
                datatype=_POINT_TYPES[VERTEX_DTYPE[name].str],
                count=1,
            )
            for name in VERTEX_DTYPE.names
        ]
        msg = self.ts.types["sensor_msgs/msg/PointCloud2"](
            header=self.header(ns, "map"),
            height=1,
            width=len(v),
            fields=fields,
            is_bigendian=False,
            point_step=VERTEX_DTYPE.itemsize,
            row_step=VERTEX_DTYPE.itemsize * len(v),
            data=np.frombuffer(v.tobytes(), dtype=np.uint8),
            is_dense=True,
        )
        self.write("/map", ns, msg)


def export_ros2bag(
    path: str | os.PathLike[str],
    out: str | os.PathLike[str],
    params_override: dict[str, Any] | None = None,
    progress: bool = False,
) -> tuple[ReplayResult, BagCounts]:
    """Replay ``path`` fast and write the ROS 2 bag directory ``out`` (must not exist).

    The bag's ``custom_data`` holds the parameters the replay ran with
    (:data:`PARAMS_KEY`, JSON), which :func:`server.io.rosbag_import.import_bag` applies."""
    out = Path(out)
    if out.exists():
        raise ValueError(f"{out} exists already; a ROS 2 bag is a new directory")
    tmp = out.with_name(f".{out.name}.part")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        params = replay_params(RecordingReader(path), params_override)
        tmp.mkdir(parents=True)
        with Writer(tmp / out.name, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            writer.set_custom_data(PARAMS_KEY, params.model_dump_json())
            bag = _BagWriter(writer, params.laser.mount)
            result = replay_fast(path, params_override, progress=progress, on_event=bag.on_event)
            bag.write_map(result.pipeline)
        result.exported = len(result.pipeline.map)
        (tmp / out.name).rename(out)
        return result, BagCounts(bag.counts)
    except WriterError as exc:
        raise ValueError(f"cannot write the bag {out}: {exc}") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
