"""Foxglove live: a WebSocket client (the ``websockets`` package, the Foxglove WebSocket
subprotocol) subscribes on loopback to a replaying session's channels and decodes what it
gets with protobuf, from the schemas the server advertised."""

from __future__ import annotations

import base64
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from websockets.sync.client import connect

from server.app.cli.main import build_parser
from server.app.foxglove_live import DEFAULT_PORT, FoxgloveLive
from server.app.session import Session
from server.app.sources.replay import ReplaySource
from server.core.events import HeadingReading, LaserScan
from server.io.export import map_vertices
from server.io.recording import SCHEMAS, RecordingReader
from server.io.recording import TOPICS as RECORDED_TOPICS
from server.io.replay import replay_events_factory, replay_fast
from server.sim.harness import free_port
from tests.interop_data import record_simulation

ROOT = Path(__file__).resolve().parents[1]
#: The subprotocol foxglove-sdk's server speaks (the Foxglove WebSocket protocol).
SUBPROTOCOL = "foxglove.sdk.v1"
TOPICS = {
    "/scan": "foxglove.LaserScan",
    "/pose": "foxglove.PoseInFrame",
    "/tf": "foxglove.FrameTransforms",
    "/map": "foxglove.PointCloud",
    "/northstar": "robotino_slam.HeadingReading",
}
#: The channels sent as JSON documents (as recorded) rather than protobuf.
JSON_TOPICS = {"/pose", "/northstar"}


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return record_simulation(tmp_path_factory.mktemp("fox") / "run.mcap", duration_s=6.0)


def _json_document(schema: dict):
    """A decoder of JSON messages that checks each against its channel's schema."""

    def decode(data: bytes) -> dict:
        doc = json.loads(data)
        jsonschema.validate(doc, schema)
        return doc

    return decode


def _decoder(channel: dict):
    """A decoder (bytes -> message) of an advertised channel: a JSON document for a JSON
    channel, else a protobuf message (its FileDescriptorSet, base64)."""
    if channel["encoding"] == "json":
        assert channel["schemaEncoding"] == "jsonschema"
        return _json_document(json.loads(channel["schema"]))
    assert channel["encoding"] == "protobuf"
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(
        pool.FindMessageTypeByName(channel["schemaName"])
    ).FromString


def test_a_client_sees_scans_poses_transforms_and_the_map(recording):
    events = list(RecordingReader(recording).events())
    scans = [e for e in events if isinstance(e, LaserScan)]
    # the EKF pose after each odometry reading, as a fast replay of the recording computes it
    poses = {
        round(t * 1e9): (x, y, th)
        for t, x, y, th in replay_fast(recording).pipeline.trajectory.array
    }
    session = Session(ReplaySource(replay_events_factory(recording), speed=1.0))
    live = FoxgloveLive(session, "127.0.0.1", free_port(), map_period_s=0.5)
    try:
        with connect(
            f"ws://127.0.0.1:{live.port}", subprotocols=[SUBPROTOCOL], open_timeout=10
        ) as ws:
            assert ws.subprotocol == SUBPROTOCOL
            channels: dict[str, dict] = {}
            deadline = time.monotonic() + 10
            while set(channels) != set(TOPICS) and time.monotonic() < deadline:
                msg = ws.recv(timeout=10)
                if isinstance(msg, str):
                    doc = json.loads(msg)
                    if doc["op"] == "advertise":
                        channels.update({c["topic"]: c for c in doc["channels"]})
            assert {t: c["schemaName"] for t, c in channels.items()} == TOPICS
            subs = {i + 1: topic for i, topic in enumerate(TOPICS)}
            ws.send(
                json.dumps(
                    {
                        "op": "subscribe",
                        "subscriptions": [
                            {"id": i, "channelId": channels[t]["id"]} for i, t in subs.items()
                        ],
                    }
                )
            )
            decoders = {t: _decoder(channels[t]) for t in TOPICS}
            session.start()
            got: dict[str, list] = {t: [] for t in TOPICS}
            deadline = time.monotonic() + 60
            while min(len(v) for v in got.values()) < 3 and time.monotonic() < deadline:
                msg = ws.recv(timeout=30)
                if isinstance(msg, bytes) and msg[0] == 0x01:  # MessageData
                    sub, log_ns = struct.unpack_from("<IQ", msg, 1)
                    topic = subs[sub]
                    got[topic].append((log_ns, decoders[topic](msg[13:])))
    finally:
        session.close()
        live.close()
    assert min(len(v) for v in got.values()) >= 3, {t: len(v) for t, v in got.items()}
    # scans: the recorded ranges, the mount as the scan's pose in base_link
    by_time = {round(s.t * 1e9): s for s in scans}
    for log_ns, m in got["/scan"]:
        ev = by_time[log_ns]
        assert m.frame_id == "base_link"
        assert m.timestamp.seconds * 10**9 + m.timestamp.nanos == log_ns
        assert m.start_angle == ev.angles[0] and m.end_angle == ev.angles[-1]
        assert np.array_equal(np.array(m.ranges), ev.ranges_m, equal_nan=True)
        assert m.pose.position.z == pytest.approx(0.40)
    # poses and transforms: the EKF pose (x, y, yaw) at their stamp
    # (/pose is the recordings' JSON document: the heading as a number for the layout's plot)
    for log_ns, m in got["/pose"]:
        assert m["frame_id"] == "world"
        assert m["timestamp"]["sec"] * 10**9 + m["timestamp"]["nsec"] == log_ns
        x, y, th = poses[log_ns]
        p, q = m["pose"]["position"], m["pose"]["orientation"]
        assert (p["x"], p["y"], p["z"]) == (x, y, 0.0) and m["theta"] == th
        assert (q["x"], q["y"]) == (0, 0)
        assert 2 * np.arctan2(q["z"], q["w"]) == pytest.approx(th, abs=1e-12)
    # NorthStar readings: the recorded ones, as recorded
    heading = {round(e.t * 1e9): e for e in events if isinstance(e, HeadingReading)}
    for log_ns, m in got["/northstar"]:
        ev = heading[log_ns]
        assert (m["t"], m["theta"], m["x"], m["y"]) == (ev.t, ev.theta, ev.x, ev.y)
        assert (m["spots_visible"], m["ok"]) == (ev.spots_visible, ev.ok)
    for _, m in got["/tf"]:
        (tf,) = m.transforms
        assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "base_link")
        x, y, th = poses[tf.timestamp.seconds * 10**9 + tf.timestamp.nanos]
        assert (tf.translation.x, tf.translation.y) == (x, y)
        assert 2 * np.arctan2(tf.rotation.z, tf.rotation.w) == pytest.approx(th, abs=1e-12)
    # the map messages, one after the other, are the session's map points in order
    clouds = []
    for _, m in got["/map"]:
        assert m.frame_id == "world" and m.point_stride == 12
        assert [(f.name, f.offset) for f in m.fields] == [("x", 0), ("y", 4), ("z", 8)]
        clouds.append(np.frombuffer(m.data, dtype="<f4").reshape(-1, 3))
        assert len(clouds[-1]) > 0
    sent = np.vstack(clouds)
    v = map_vertices(session.pipeline.map)[: len(sent)]
    assert len(v) == len(sent)
    assert np.array_equal(sent, np.column_stack([v["x"], v["y"], v["z"]]))


def _panel_topics(config: dict) -> set[str]:
    """The topics a layout's panels read: 3D topics, plot paths, raw-message paths."""
    topics: set[str] = set()
    for panel_id, cfg in config["configById"].items():
        kind = panel_id.split("!")[0]
        if kind == "3D":
            topics |= set(cfg["topics"])
        elif kind == "Plot":
            topics |= {p["value"].split(".")[0] for p in cfg["paths"]}
        elif kind == "RawMessages":
            topics.add(cfg["topicPath"].split(".")[0])
    return topics


def _layout_ids(node) -> set[str]:
    if isinstance(node, str):
        return {node}
    return _layout_ids(node["first"]) | _layout_ids(node["second"])


def test_the_shipped_layout_reads_topics_our_recordings_and_live_server_have():
    config = json.loads((ROOT / "docs" / "foxglove_layout.json").read_text())
    assert _layout_ids(config["layout"]) == set(config["configById"])
    kinds = {i.split("!")[0] for i in config["configById"]}
    assert {"3D", "Plot", "RawMessages"} <= kinds
    assert _panel_topics(config) <= set(RECORDED_TOPICS) | set(TOPICS)
    # every field a plot reads exists in the recording's schema, and a topic the live server
    # has too goes out live as that same JSON document (a protobuf /pose has no theta)
    for cfg in (c for i, c in config["configById"].items() if i.startswith("Plot")):
        for p in cfg["paths"]:
            topic, *fields = p["value"].split(".")
            assert topic not in TOPICS or topic in JSON_TOPICS, p["value"]
            props = SCHEMAS[RECORDED_TOPICS[topic]]
            for f in fields:
                props = props["properties"][f]


def test_foxglove_port_is_optional_and_defaults_to_foxglove_s_own():
    parse = build_parser().parse_args
    assert parse(["run", "--foxglove"]).foxglove == 8765 == DEFAULT_PORT
    assert parse(["run", "--foxglove", "9001"]).foxglove == 9001
    assert parse(["run"]).foxglove is None


def test_run_with_foxglove_serves_the_live_robot(tmp_path):
    api, fox = free_port(), free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "server.app.cli.main",
            "run",
            "--headless",
            "--api-port",
            str(api),
            "--foxglove",
            str(fox),
        ],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        lines = []
        while not any(line.startswith("Foxglove:") for line in lines):
            line = proc.stdout.readline()
            assert line, "".join(lines)
            lines.append(line)
        assert f"Foxglove:  ws://127.0.0.1:{fox}\n" in lines
        with connect(f"ws://127.0.0.1:{fox}", subprotocols=[SUBPROTOCOL], open_timeout=10) as ws:
            channels: dict[str, dict] = {}
            while set(channels) != set(TOPICS):
                doc = json.loads(ws.recv(timeout=10))
                if doc["op"] == "advertise":
                    channels.update({c["topic"]: c for c in doc["channels"]})
            ws.send(
                json.dumps(
                    {
                        "op": "subscribe",
                        "subscriptions": [{"id": 7, "channelId": channels["/scan"]["id"]}],
                    }
                )
            )
            decode = _decoder(channels["/scan"])
            deadline = time.monotonic() + 60
            scan = None
            while scan is None and time.monotonic() < deadline:
                msg = ws.recv(timeout=30)
                if isinstance(msg, bytes) and msg[0] == 0x01:
                    assert struct.unpack_from("<I", msg, 1)[0] == 7
                    scan = decode(msg[13:])
        assert scan is not None and len(scan.ranges) > 500  # an URG-04LX scan, simulated
        assert scan.frame_id == "base_link"
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0, out


def test_a_busy_port_is_a_clear_error_and_leaves_the_session_alone(recording):
    session = Session(ReplaySource(replay_events_factory(recording), speed=None))
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        with pytest.raises(RuntimeError, match="Address already in use"):
            FoxgloveLive(session, "127.0.0.1", busy.getsockname()[1])
    assert session._recorders == []
