"""Foxglove live: a session's data over the Foxglove WebSocket protocol (``foxglove-sdk``).

Channels (protobuf, Foxglove's own schemas), all in the session's time base (seconds since
the session started, as the events are stamped):

- ``/scan`` ``foxglove.LaserScan``: every scan, frame ``base_link``, ``pose`` = the laser
  mount (as in the recordings, so the 3D panel draws the scan where the laser is);
- ``/pose`` ``foxglove.PoseInFrame``: the EKF pose after each odometry reading, frame
  ``world``; JSON, the recordings' document (:func:`server.io.recording.pose_message`, with
  ``t`` and ``theta``), so the shipped layout's heading plot reads ``/pose.theta`` live too;
- ``/northstar`` ``robotino_slam.HeadingReading``: each NorthStar reading, JSON as recorded;
- ``/tf`` ``foxglove.FrameTransforms``: ``world -> base_link`` with each pose;
- ``/map`` ``foxglove.PointCloud``: the map points added since the last message, every
  ``map_period_s`` of event time, frame ``world``, fields x y z (float32, 12 bytes a point);
  a client that subscribes gets the whole map first (one message per map chunk), so a 3D
  panel with a long decay time shows all of it.

The publisher is a session recorder: it is called in the session thread after each event
is stepped, with the pipeline held still, and only encodes for channels that have a
subscriber.
"""

from __future__ import annotations

import json
import math
import threading
from typing import Any

import foxglove
import numpy as np
from foxglove.channels import (
    FrameTransformsChannel,
    LaserScanChannel,
    PointCloudChannel,
)
from foxglove.messages import (
    FrameTransform,
    FrameTransforms,
    LaserScan,
    PackedElementField,
    PackedElementFieldNumericType,
    PointCloud,
    Pose,
    Quaternion,
    Timestamp,
    Vector3,
)

from server.app.session import Session
from server.core.events import Event, HeadingReading, OdometryReading
from server.core.events import LaserScan as ScanEvent
from server.core.params import LaserMount
from server.io.recording import SCHEMAS, TOPICS, encode_event, pose_message
from server.io.ros_frames import matrix_quaternion, yaw_quaternion

#: Default port (Foxglove's own default).
DEFAULT_PORT = 8765
_XYZ_FIELDS = [
    PackedElementField(name=n, offset=4 * i, type=PackedElementFieldNumericType.Float32)
    for i, n in enumerate("xyz")
]


def _ns(t: float) -> int:
    return max(0, round(t * 1e9)) if math.isfinite(t) else 0


def _stamp(t: float) -> Timestamp:
    ns = _ns(t)
    return Timestamp(ns // 10**9, ns % 10**9)


def _json_channel(topic: str, context: foxglove.Context) -> foxglove.Channel:
    """A JSON channel on ``topic`` with the recordings' schema for it."""
    name = TOPICS[topic]
    schema = foxglove.Schema(
        name=name, encoding="jsonschema", data=json.dumps(SCHEMAS[name]).encode()
    )
    return foxglove.Channel(topic, schema=schema, message_encoding="json", context=context)


def _json(doc: dict[str, Any]) -> bytes:
    return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()


def _quat(q: tuple[float, float, float, float]) -> Quaternion:
    return Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])


def _mount_pose(m: LaserMount) -> Pose:
    return Pose(
        position=Vector3(x=m.x, y=m.y, z=m.z), orientation=_quat(matrix_quaternion(m.rotation()))
    )


class _Listener(foxglove.ServerListener):
    """Asks for the whole map when a client subscribes to ``/map``."""

    def __init__(self, live: FoxgloveLive) -> None:
        self.live = live

    def on_subscribe(self, client: object, channel: object) -> None:
        if getattr(channel, "topic", None) == "/map":
            self.live.resend_map.set()


class FoxgloveLive:
    """Serves ``session`` on ``host:port`` until :meth:`close` (see the module docstring)."""

    def __init__(
        self,
        session: Session,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        map_period_s: float = 1.0,
    ) -> None:
        self.session = session
        self.map_period_s = map_period_s
        self.resend_map = threading.Event()
        self.context = foxglove.Context()
        ctx = self.context
        self.scan = LaserScanChannel("/scan", context=ctx)
        self.pose = _json_channel("/pose", ctx)
        self.northstar = _json_channel("/northstar", ctx)
        self.tf = FrameTransformsChannel("/tf", context=ctx)
        self.map = PointCloudChannel("/map", context=ctx)
        self._sent_points = 0
        self._map_t = -math.inf
        self.server = foxglove.start_server(
            name="robotino-slam",
            host=host,
            port=port,
            context=ctx,
            server_listener=_Listener(self),
        )
        session.add_recorder(self)

    @property
    def port(self) -> int:
        """The port the server listens on."""
        return self.server.port

    def close(self) -> None:
        """Stop publishing and stop the server."""
        self.session.remove_recorder(self)
        self.server.stop()

    # -- the session thread ----------------------------------------------------------------
    def __call__(self, event: Event) -> None:
        """Publish what ``event`` changed (called in the session thread, pipeline held)."""
        p = self.session.pipeline
        if isinstance(event, ScanEvent) and self.scan.has_sinks():
            a = event.angles
            self.scan.log(
                LaserScan(
                    timestamp=_stamp(event.t),
                    frame_id="base_link",
                    pose=_mount_pose(p.params.laser.mount),
                    start_angle=float(a[0]) if a.size else 0.0,
                    end_angle=float(a[-1]) if a.size else 0.0,
                    ranges=event.ranges_m.tolist(),
                ),
                log_time=_ns(event.t),
            )
        elif isinstance(event, OdometryReading) and len(p.trajectory):
            t, x, y, th = (float(v) for v in p.trajectory.array[-1])
            if self.pose.has_sinks() and all(map(math.isfinite, (x, y, th))):
                self.pose.log(_json(pose_message(_ns(t), t, x, y, th)), log_time=_ns(t))
            if self.tf.has_sinks():
                tf = FrameTransform(
                    timestamp=_stamp(t),
                    parent_frame_id="world",
                    child_frame_id="base_link",
                    translation=Vector3(x=x, y=y, z=0.0),
                    rotation=_quat(yaw_quaternion(th)),
                )
                self.tf.log(FrameTransforms(transforms=[tf]))
        elif isinstance(event, HeadingReading) and self.northstar.has_sinks():
            _, doc = encode_event(event, p.params.laser.mount, _ns(event.t))
            self.northstar.log(_json(doc), log_time=_ns(event.t))
        self._publish_map(event.t)

    def _publish_map(self, t: float) -> None:
        store = self.session.pipeline.map
        if self.resend_map.is_set():
            self.resend_map.clear()
            self._sent_points = 0
            self._map_t = -math.inf
        if t - self._map_t < self.map_period_s or len(store) == self._sent_points:
            return
        self._map_t = t
        if not self.map.has_sinks():
            return
        start = 0
        for chunk in store.chunks:
            end = start + chunk.size
            if end > self._sent_points:
                xyz = chunk.project(max(0, self._sent_points - start)).xyz
                self.map.log(
                    PointCloud(
                        timestamp=_stamp(t),
                        frame_id="world",
                        point_stride=12,
                        fields=_XYZ_FIELDS,
                        data=np.ascontiguousarray(xyz, dtype=np.float32).tobytes(),
                    )
                )
            start = end
        self._sent_points = start
