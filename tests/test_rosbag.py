"""ROS bags in and out, checked with rosbags' own readers and writers: test bags are built
with rosbags' writers from a simulated run (ROS 1, ROS 2 sqlite3, ROS 2 MCAP); the export is
read back with rosbags' AnyReader; a round trip export -> import -> replay gives the map."""

from __future__ import annotations

import fcntl
import json
import os
import pty
import shutil
import struct
import subprocess
import sys
import termios
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from plyfile import PlyData
from rosbags.highlevel import AnyReader

from server.app.cli.main import main as cli
from server.core.events import HeadingReading, LaserScan, OdometryReading, ParamChange
from server.core.params import Params
from server.io.export import VERTEX_DTYPE, map_vertices
from server.io.recording import McapRecorder, RecordingReader
from server.io.replay import replay_fast
from server.io.rosbag_export import TOPICS
from server.io.rosbag_import import BagImportError, import_bag
from tests.interop_data import (
    BAG_MOUNT,
    record_simulation,
    write_ros1_bag,
    write_ros2_bag,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("rosbag")
    rec = record_simulation(d / "run.mcap", duration_s=8.0)
    return {
        "dir": d,
        "recording": rec,
        "ros1": write_ros1_bag(rec, d / "run.bag"),
        "sqlite3": write_ros2_bag(rec, d / "run_sqlite3", "sqlite3"),
        "mcap": write_ros2_bag(rec, d / "run_mcap", "mcap"),
    }


def _by_kind(path):
    evs = list(RecordingReader(path).events())
    return (
        [e for e in evs if isinstance(e, LaserScan)],
        [e for e in evs if isinstance(e, OdometryReading)],
    )


@pytest.mark.parametrize("kind", ["ros1", "sqlite3", "mcap"])
def test_import_reads_scans_odometry_and_the_tf_mount(data, kind, tmp_path):
    out = tmp_path / "imported.mcap"
    result = import_bag(data[kind], out, mount_from_tf=True)
    scans0, odo0 = _by_kind(data["recording"])
    scans, odo = _by_kind(out)
    assert (result.scans, result.odometry) == (len(scans0), len(odo0)) == (len(scans), len(odo))
    t0 = result.t0 - 1_700_000_000  # the bags' stamps are epoch-like: 1.7e9 s + t
    for a, b in zip(scans0, scans, strict=True):
        assert b.t == pytest.approx(a.t - t0, abs=1e-9)
        assert np.array_equal(b.ranges_m, a.ranges_m.astype(np.float32), equal_nan=True)
        assert np.allclose(b.angles, a.angles, atol=1e-6)  # float32 angle_min / increment
        assert b.time_increment == np.float32(a.time_increment)
    for a, b in zip(odo0, odo, strict=True):
        assert (b.x, b.y, b.vx, b.vy, b.omega) == (a.x, a.y, a.vx, a.vy, a.omega)
        assert b.phi == pytest.approx(a.phi, abs=1e-12)
        assert b.t == pytest.approx(a.t - t0, abs=1e-9)
    params = RecordingReader(out).params
    assert np.allclose(params.laser.mount.matrix(), BAG_MOUNT.matrix(), atol=1e-12)
    # the imported recording replays and maps
    replay = replay_fast(out)
    assert replay.pipeline.counts.scans == len(scans) and len(replay.pipeline.map) > 10_000


def test_an_imported_bag_replays_and_exports_from_the_command_line(data, tmp_path, capsys):
    """The recording an import writes is one the ``replay`` and ``export`` commands take:
    they find the map a fast replay of the original run finds (the bag's scans are the
    run's, to float32 precision)."""
    rec = tmp_path / "imported.mcap"
    assert cli(["import", str(data["ros1"]), "--out", str(rec), "--odom-topic", "/odom"]) == 0
    capsys.readouterr()
    assert cli(["replay", str(rec), "--fast", "--json"]) == 0
    fig = json.loads(capsys.readouterr().out)
    original = replay_fast(data["recording"]).pipeline
    assert fig["scans"] == original.counts.scans and fig["points"] == len(original.map)
    ply = tmp_path / "map.ply"
    assert cli(["export", str(rec), "--format", "ply", "--out", str(ply)]) == 0
    vertex = PlyData.read(ply)["vertex"]
    assert vertex.count == len(original.map)
    xyz = np.column_stack([vertex["x"], vertex["y"], vertex["z"]]).astype(float)
    assert np.abs(xyz - original.map.points()).max() < 2e-6


def test_mount_from_tf_follows_a_chain_of_frames_on_tf(data, tmp_path):
    """No /tf_static: the mount comes from /tf's first transforms, base_link -> mast ->
    laser_frame composed."""
    bag = write_ros1_bag(data["recording"], tmp_path / "tf.bag", tf_topic="/tf")
    out = tmp_path / "tf.mcap"
    result = import_bag(bag, out, mount_from_tf=True)
    assert result.topics == {"scan": "/base_scan", "odom": "/odom"}
    mount = RecordingReader(out).params.laser.mount
    assert np.allclose(mount.matrix(), BAG_MOUNT.matrix(), atol=1e-12)


def test_without_mount_from_tf_the_parameters_mount_is_used(data, tmp_path):
    out = tmp_path / "a.mcap"
    import_bag(data["mcap"], out)
    assert RecordingReader(out).params.laser.mount.z == 0.40


def test_missing_or_ambiguous_topics_exit_2_listing_the_bag_and_write_nothing(
    data, tmp_path, capsys
):
    out = tmp_path / "x.mcap"
    assert cli(["import", str(data["ros1"]), "--out", str(out), "--scan-topic", "/nope"]) == 2
    err = capsys.readouterr().err
    assert "no topic '/nope'" in err
    for line in ("/base_scan  [sensor_msgs/msg/LaserScan]", "/odom  [nav_msgs/msg/Odometry]"):
        assert line in err
    assert not out.exists() and list(tmp_path.iterdir()) == []
    # a topic of the wrong type
    odom_is_a_scan = ["--odom-topic", "/base_scan"]
    assert cli(["import", str(data["sqlite3"]), "--out", str(out), *odom_is_a_scan]) == 2
    err = capsys.readouterr().err
    assert "carries sensor_msgs/msg/LaserScan, not nav_msgs/msg/Odometry" in err
    assert "/tf_static  [tf2_msgs/msg/TFMessage]" in err and not out.exists()
    # two LaserScan topics: the user must choose
    two = write_ros1_bag(data["recording"], tmp_path / "two.bag", extra_scan_topic=True)
    assert cli(["import", str(two), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "several sensor_msgs/msg/LaserScan topics (/base_scan, /scan2)" in err
    assert "--scan-topic" in err and not out.exists()
    assert cli(["import", str(two), "--out", str(out), "--scan-topic", "/scan2"]) == 0
    assert out.exists()
    # not a bag at all
    with pytest.raises(BagImportError, match="neither a ROS 1 bag"):
        import_bag(data["recording"], tmp_path / "y.mcap")
    assert not (tmp_path / "y.mcap").exists()


def test_mount_from_tf_without_tf_is_a_clear_error(data, tmp_path):
    bag = tmp_path / "exported"
    assert cli(["export", str(data["recording"]), "--format", "ros2bag", "--out", str(bag)]) == 0
    # drop the bag's tf topics: rewrite it with rosbags, keeping scans and odometry only
    from rosbags.rosbag2 import StoragePlugin, Writer

    slim = tmp_path / "slim"
    with AnyReader([bag]) as r, Writer(slim, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        keep = [c for c in r.connections if c.topic in ("/scan", "/odom")]
        out_conns = {
            c.id: w.add_connection(c.topic, c.msgtype, typestore=r.typestore) for c in keep
        }
        for c, ns, raw in r.messages(connections=keep):
            w.write(out_conns[c.id], ns, raw)
    with pytest.raises(BagImportError, match=r"no tf2_msgs/msg/TFMessage topic"):
        import_bag(slim, tmp_path / "z.mcap", mount_from_tf=True)
    assert not (tmp_path / "z.mcap").exists()


def test_export_is_a_ros2_bag_that_rosbags_reads(data, tmp_path):
    bag = tmp_path / "bag"
    assert cli(["export", str(data["recording"]), "--format", "ros2bag", "--out", str(bag)]) == 0
    assert (bag / "metadata.yaml").is_file()
    # the storage file as ros2 bag play's MCAP plugin reads it: profile ros2, CDR messages,
    # ros2msg schemas (read with the mcap package, not rosbags)
    (storage,) = bag.glob("*.mcap")
    with open(storage, "rb") as f:
        reader = make_reader(f)
        profile, summary = reader.get_header().profile, reader.get_summary()
    assert profile == "ros2"
    assert {c.topic: c.message_encoding for c in summary.channels.values()} == dict.fromkeys(
        TOPICS, "cdr"
    )
    assert {s.name: s.encoding for s in summary.schemas.values()} == {
        t: "ros2msg" for t in TOPICS.values()
    }
    scans0, odo0 = _by_kind(data["recording"])
    headings0 = [
        e for e in RecordingReader(data["recording"]).events() if isinstance(e, HeadingReading)
    ]
    replay = replay_fast(data["recording"])
    with AnyReader([bag]) as r:
        assert {c.topic: c.msgtype for c in r.connections} == TOPICS
        assert all(c.ext.serialization_format == "cdr" for c in r.connections)
        msgs: dict[str, list] = {t: [] for t in TOPICS}
        for c, ns, raw in r.messages():
            msgs[c.topic].append((ns, r.deserialize(raw, c.msgtype)))
    assert len(msgs["/scan"]) == len(scans0) and len(msgs["/odom"]) == len(odo0)
    assert len(msgs["/northstar"]) == sum(h.ok for h in headings0)
    logs = [ns for t in TOPICS for ns, _ in msgs[t]]
    assert len(set(logs)) == len(logs)  # strictly ordered log times
    for (_, m), ev in zip(msgs["/scan"], scans0, strict=True):
        assert m.header.frame_id == "laser"
        assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == round(ev.t * 1e9)
        assert np.array_equal(m.ranges, ev.ranges_m.astype(np.float32), equal_nan=True)
        assert len(m.ranges) == ev.angles.size
    for (_, m), ev in zip(msgs["/odom"], odo0, strict=True):
        assert (m.header.frame_id, m.child_frame_id) == ("odom", "base_link")
        assert (m.pose.pose.position.x, m.pose.pose.position.y) == (ev.x, ev.y)
    (_, static), *_ = msgs["/tf_static"]
    (tf,) = static.transforms
    assert (tf.header.frame_id, tf.child_frame_id) == ("base_link", "laser")
    assert tf.transform.translation.z == 0.40
    frames = {(t.header.frame_id, t.child_frame_id) for _, m in msgs["/tf"] for t in m.transforms}
    assert frames == {("odom", "base_link"), ("map", "odom")}
    # map -> odom composed with odom -> base_link is the EKF pose at the last odometry
    _, last = msgs["/tf"][-1]
    mo, ob = (
        {(t.header.frame_id, t.child_frame_id): t.transform for t in last.transforms}[k]
        for k in (("map", "odom"), ("odom", "base_link"))
    )
    yaw = 2 * np.arctan2(mo.rotation.z, mo.rotation.w)
    x = mo.translation.x + np.cos(yaw) * ob.translation.x - np.sin(yaw) * ob.translation.y
    y = mo.translation.y + np.sin(yaw) * ob.translation.x + np.cos(yaw) * ob.translation.y
    ekf = replay.pipeline.trajectory.array
    at = ekf[ekf[:, 0] <= odo0[-1].t][-1]
    assert (x, y) == pytest.approx((at[1], at[2]), abs=1e-9)
    # the map: one PointCloud2 holding every point of the replay's map
    ((_, cloud),) = msgs["/map"]
    assert cloud.header.frame_id == "map" and cloud.point_step == VERTEX_DTYPE.itemsize
    assert [(f.name, f.offset, f.datatype) for f in cloud.fields] == [
        ("x", 0, 7),
        ("y", 4, 7),
        ("z", 8, 7),
        ("scan", 12, 6),
        ("t", 16, 8),
        ("range", 24, 7),
    ]
    points = np.frombuffer(cloud.data.tobytes(), dtype=VERTEX_DTYPE)
    assert cloud.width == len(points) == len(replay.pipeline.map)
    assert np.array_equal(points, map_vertices(replay.pipeline.map))


def test_round_trip_export_import_replay_gives_the_same_map(data, tmp_path):
    """Tolerance: ROS stores ranges, angles and the time increment as float32 and stamps as
    integer nanoseconds, so the map agrees to float32 precision, not bit for bit: a point
    moves by at most a step or two of its float32 coordinates (2e-6 m bounds that up to
    16 m from the origin; these runs stay within 4 m), and the poses the filter and the
    smoother take from the walls by a few 1e-8 m."""
    bag, back = tmp_path / "bag", tmp_path / "back.mcap"
    assert cli(["export", str(data["recording"]), "--format", "ros2bag", "--out", str(bag)]) == 0
    assert cli(["import", str(bag), "--out", str(back), "--mount-from-tf"]) == 0
    a, b = replay_fast(data["recording"]).pipeline, replay_fast(back).pipeline
    assert b.params == a.params  # the bag carried the run's parameters
    assert (b.counts.scans, b.counts.odometry, b.counts.headings) == (
        a.counts.scans,
        a.counts.odometry,
        a.counts.headings,
    )
    assert len(b.map) == len(a.map)
    assert np.array_equal(b.map.field("scan"), a.map.field("scan"))
    assert np.abs(b.map.points().astype(float) - a.map.points()).max() < 2e-6
    # the slam filter takes the float32 ranges' walls: its poses agree to a few 1e-8 m
    assert np.abs(b.trajectory.array - a.trajectory.array).max() < 1e-6


def test_round_trip_carries_parameter_changes_and_a_moved_mount(data, tmp_path):
    """A run switched to ``slam`` with the laser raised 1 cm mid-way: the bag holds the
    change; its /tf_static, like the replay, has the raised mount from the start (a
    recorded estimation change holds over the whole run, as a live re-tune makes it:
    server.io.replay); the imported run replays the same."""
    rec = tmp_path / "changed.mcap"
    change = {"ekf": {"mode": "slam"}, "laser": {"mount": {"z": 0.41}}}
    reader = RecordingReader(data["recording"])
    with McapRecorder(rec, reader.params, fsync=False) as r:
        for i, ev in enumerate(reader.events()):
            r(ev)
            if i == 400:
                r(ParamChange(ev.t, change))
    bag, back = tmp_path / "bag", tmp_path / "back.mcap"
    assert cli(["export", str(rec), "--format", "ros2bag", "--out", str(bag)]) == 0
    with AnyReader([bag]) as ar:
        statics = [
            ar.deserialize(raw, c.msgtype).transforms[0].transform.translation.z
            for c, _, raw in ar.messages([c for c in ar.connections if c.topic == "/tf_static"])
        ]
    assert statics == [0.41]
    assert cli(["import", str(bag), "--out", str(back)]) == 0
    changes = [e for e in RecordingReader(back).events() if isinstance(e, ParamChange)]
    assert len(changes) == 1
    assert Params().updated(changes[0].changes) == Params().updated(change)
    a, b = replay_fast(rec).pipeline, replay_fast(back).pipeline
    assert a.params.ekf.mode == b.params.ekf.mode == "slam"
    assert b.params.laser.mount.z == 0.41 and len(b.map) == len(a.map)
    assert np.abs(b.map.points().astype(float) - a.map.points()).max() < 2e-6


def _run_cli(args: list[str], stderr) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    return subprocess.run(
        [sys.executable, "-m", "server.app.cli.main", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=stderr,
        env=env,
        timeout=120,
    )


def _on_a_terminal(args: list[str]) -> tuple[subprocess.CompletedProcess, str]:
    """Run the CLI with stderr on a 100-column pseudo-terminal; (result, what it showed)."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    try:
        done = _run_cli(args, slave)
        os.close(slave)
        chunks = []
        while True:
            try:
                chunk = os.read(master, 65536)
            except OSError:  # EIO: the child side is closed and drained
                break
            if not chunk:
                break
            chunks.append(chunk)
    finally:
        os.close(master)
    return done, b"".join(chunks).decode(errors="replace")


def test_progress_bar_on_a_terminal_quiet_when_piped(data, tmp_path):
    """An import and an export (ros2bag) each: a tqdm bar that reaches 100 % on a terminal,
    not a byte on stderr when it is a pipe."""
    runs = {
        "import": (["import", str(data["mcap"]), "--out"], ".mcap", ["import run_mcap", "msg"]),
        "export": (
            ["export", str(data["recording"]), "--format", "ros2bag", "--out"],
            "",
            ["replay run.mcap", "B/s"],
        ),
    }
    for name, (args, suffix, shows) in runs.items():
        piped = _run_cli([*args, str(tmp_path / f"{name}_piped{suffix}")], subprocess.PIPE)
        assert piped.returncode == 0 and piped.stderr == b"", name
        shown, text = _on_a_terminal([*args, str(tmp_path / f"{name}_tty{suffix}")])
        assert shown.returncode == 0, name
        assert "100%" in text and all(s in text for s in shows), (name, text)


def test_export_refuses_an_existing_directory_and_leaves_no_partial_bag(data, tmp_path):
    bag = tmp_path / "bag"
    bag.mkdir()
    assert cli(["export", str(data["recording"]), "--format", "ros2bag", "--out", str(bag)]) == 2
    assert list(bag.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["bag"]
    shutil.rmtree(bag)
