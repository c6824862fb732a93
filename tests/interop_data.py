"""Test data for the interoperability tests: a short simulated run recorded to MCAP, and
ROS bags built from it with rosbags' own writers (there is no ROS here)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from server.core.events import LaserScan, OdometryReading
from server.core.params import LaserMount, Params
from server.core.pipeline import Pipeline
from server.io.recording import McapRecorder, read_events
from server.io.ros_frames import matrix_quaternion, yaw_quaternion
from server.sim.simulation import LockstepSimulation

#: The mount the test bags carry on /tf_static (not the default, so --mount-from-tf shows).
BAG_MOUNT = LaserMount(x=0.05, y=-0.02, z=0.45, roll=0.0, pitch=-1.5707963267948966, yaw=0.1)


def record_simulation(path: Path, duration_s: float = 12.0, params: Params | None = None) -> Path:
    """A ``duration_s`` two-pass drive in fiee_corridor (seed 1), recorded as a live run."""
    params = params or Params()
    sim = LockstepSimulation(
        "fiee_corridor", "two-pass", 1, mount=params.laser.mount.matrix(), duration_s=duration_s
    )
    pipeline = Pipeline(params)
    with McapRecorder(path, params, pipeline=pipeline, fsync=False) as rec:

        def consume(ev):
            command = pipeline.step(ev)
            rec(ev)
            return command

        sim.run(consume)
    return path


def _messages(ts, recording: Path, ros1: bool, tf_topic: str = "/tf_static"):
    """(topic, msgtype, log ns, message) of the recording's scans and odometry, in order,
    and BAG_MOUNT first: on /tf_static as one transform base_link -> laser_frame, or on
    ``tf_topic`` "/tf" as a chain of two (base_link -> mast: the translation, mast ->
    laser_frame: the rotation)."""
    T = ts.types
    Time = T["builtin_interfaces/msg/Time"]

    def header(t: float, frame: str, seq: int = 0):
        ns = round(t * 1e9) + 1_700_000_000 * 10**9  # epoch-like stamps, as a real robot's
        kw = {"seq": seq} if ros1 else {}
        return T["std_msgs/msg/Header"](
            stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame, **kw
        ), ns

    V3, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    m = BAG_MOUNT
    q = matrix_quaternion(m.rotation())

    def transform(parent: str, child: str, xyz, quat):
        h, _ = header(0.0, parent)
        return h, T["geometry_msgs/msg/TransformStamped"](
            header=h,
            child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=V3(x=xyz[0], y=xyz[1], z=xyz[2]),
                rotation=Q(x=quat[0], y=quat[1], z=quat[2], w=quat[3]),
            ),
        )

    if tf_topic == "/tf_static":
        h, tf = transform("base_link", "laser_frame", (m.x, m.y, m.z), q)
        tfs = [tf]
    else:
        h, mast = transform("base_link", "mast", (m.x, m.y, m.z), (0.0, 0.0, 0.0, 1.0))
        _, tf = transform("mast", "laser_frame", (0.0, 0.0, 0.0), q)
        tfs = [tf, mast]
    yield (
        tf_topic,
        "tf2_msgs/msg/TFMessage",
        h.stamp.sec * 10**9,
        T["tf2_msgs/msg/TFMessage"](transforms=tfs),
    )
    last = 0
    for i, ev in enumerate(read_events(recording)):
        if isinstance(ev, LaserScan):
            h, ns = header(ev.t, "laser_frame", i)
            a = ev.angles
            msg = T["sensor_msgs/msg/LaserScan"](
                header=h,
                angle_min=float(a[0]),
                angle_max=float(a[-1]),
                angle_increment=float((a[-1] - a[0]) / (a.size - 1)),
                time_increment=ev.time_increment,
                scan_time=ev.scan_time,
                range_min=0.02,
                range_max=5.6,
                ranges=ev.ranges_m.astype(np.float32),
                intensities=np.empty(0, np.float32),
            )
            topic, typ = "/base_scan", "sensor_msgs/msg/LaserScan"
        elif isinstance(ev, OdometryReading):
            h, ns = header(ev.t, "odom", i)
            qz = yaw_quaternion(ev.phi)
            cov = np.zeros(36)
            msg = T["nav_msgs/msg/Odometry"](
                header=h,
                child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=T["geometry_msgs/msg/Pose"](
                        position=T["geometry_msgs/msg/Point"](x=ev.x, y=ev.y, z=0.0),
                        orientation=Q(x=qz[0], y=qz[1], z=qz[2], w=qz[3]),
                    ),
                    covariance=cov,
                ),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](
                        linear=V3(x=ev.vx, y=ev.vy, z=0.0), angular=V3(x=0.0, y=0.0, z=ev.omega)
                    ),
                    covariance=cov,
                ),
            )
            topic, typ = "/odom", "nav_msgs/msg/Odometry"
        else:
            continue
        last = max(last + 1, ns)  # receive order, as a ROS node logs it
        yield topic, typ, last, msg


def write_ros1_bag(
    recording: Path, path: Path, extra_scan_topic: bool = False, tf_topic: str = "/tf_static"
) -> Path:
    """A ROS 1 bag (rosbags.rosbag1.Writer) of the recording's scans and odometry, the mount
    on ``tf_topic`` (see :func:`_messages`)."""
    ts = get_typestore(Stores.ROS1_NOETIC)  # it lacks tf2_msgs: registered from its .msg
    ts.register(
        get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
    )
    with Writer1(path) as w:
        conns = {}
        for topic, typ, ns, msg in _messages(ts, recording, ros1=True, tf_topic=tf_topic):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=ts)
            w.write(conns[topic], ns, ts.serialize_ros1(msg, typ))
            if extra_scan_topic and typ.endswith("LaserScan"):
                if "/scan2" not in conns:
                    conns["/scan2"] = w.add_connection("/scan2", typ, typestore=ts)
                w.write(conns["/scan2"], ns, ts.serialize_ros1(msg, typ))
    return path


def write_ros2_bag(recording: Path, path: Path, storage: str) -> Path:
    """A ROS 2 bag (rosbags.rosbag2.Writer, ``storage`` "sqlite3" or "mcap", CDR)."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
    with Writer2(path, version=9, storage_plugin=plugin) as w:
        conns = {}
        for topic, typ, ns, msg in _messages(ts, recording, ros1=False):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=ts)
            w.write(conns[topic], ns, ts.serialize_cdr(msg, typ))
    return path
