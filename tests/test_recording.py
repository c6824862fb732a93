"""MCAP recordings: exact round trip, crash safety, exact replay, headless recording, REST."""

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
import tracemalloc
from argparse import Namespace
from pathlib import Path

import numpy as np
import pytest
import requests
from mcap.reader import make_reader
from plyfile import PlyData

from server.app.api.app import create_app
from server.app.cli.export import main as main_export
from server.app.cli.replay import main as main_replay
from server.app.recordings import (
    RecordingManager,
    RecordingNameError,
    record_session,
    recording_path,
)
from server.app.session import Session
from server.app.sources.replay import ReplaySource
from server.core.events import (
    BumperReading,
    DriveCommand,
    HeadingReading,
    IrReading,
    LaserScan,
    OdometryReading,
    ParamChange,
)
from server.core.params import Params
from server.core.pipeline import Pipeline
from server.io.recording import McapRecorder, RecordingError, RecordingReader, read_events
from server.io.replay import load_params_file, replay_fast, start_aligned_trajectory_error
from server.sim.harness import free_port, serve
from server.sim.synthetic import STEP_RAD, corridor_stream
from tests.test_pipeline import _standing_still
from tests.test_pipeline import run as run_pipeline

ROOT = Path(__file__).resolve().parents[1]


def odd_events():
    """Every event type, with the values JSON cannot hold directly."""
    rng = np.random.default_rng(3)
    ranges = rng.uniform(0.02, 4.0, 682)
    ranges[[0, 5, 681]] = np.nan
    ranges[7] = np.inf
    ranges[8] = -np.inf
    urg = (np.arange(44, 726) - 384) * STEP_RAD
    return [
        OdometryReading(0.1, 1e-17, -0.0, math.pi, 0.1 + 0.2, 1 / 3, -2.5e-300, 7),
        DriveCommand(0.15, 0.2, -0.05, 0.3),
        IrReading(0.2, (0.3, 0.04, math.nan, 0.1, 0.2, 0.25, 0.3, 0.3, 1 / 7)),
        BumperReading(0.21, True),
        HeadingReading(0.22, -3.1, 12.5, -7.25, 2, False),
        LaserScan(0.3, urg, ranges, 0.1 / 1024, 0.1),
        LaserScan(0.4, np.linspace(-1.0, 1.0, 11), np.full(11, 2.0), 1e-4, 0.1),
        LaserScan(0.5, rng.uniform(-2, 2, 5), rng.uniform(0, 4, 5), 1e-4, 0.1),
        LaserScan(0.6, np.zeros(0), np.zeros(0), 1e-4, 0.1),
        ParamChange(0.7, {"ekf": {"r_theta": 0.02, "q_wheel": [0.1, 0.2, 0.3]}}),
    ]


def test_every_event_round_trips_exactly_with_nan_and_inf(tmp_path):
    events = odd_events() + list(corridor_stream(2.0))
    path = tmp_path / "odd.mcap"
    with McapRecorder(path, Params().updated({"ekf": {"mode": "thesis"}})) as rec:
        for ev in events:
            rec(ev)
        rec.write_truth(0.5, 1.0, 2.0, 0.25)
    reader = RecordingReader(path)
    back = list(reader.events())
    assert back == events
    # bit for bit, including the sign of zero and NaN positions
    assert math.copysign(1.0, back[0].y) == -1.0
    assert np.array_equal(back[5].angles, events[5].angles)
    assert np.isnan(back[5].ranges_m[[0, 5, 681]]).all() and back[5].ranges_m[8] == -np.inf
    assert reader.params.ekf.mode == "thesis"
    assert reader.stats.events == len(events) and not reader.stats.truncated
    assert np.array_equal(reader.truth(), [[0.5, 1.0, 2.0, 0.25]])


def test_file_opens_in_a_standard_mcap_reader_with_foxglove_schemas(tmp_path):
    path = tmp_path / "fox.mcap"
    p = Pipeline()
    with McapRecorder(path, pipeline=p) as rec:
        for ev in corridor_stream(1.0):
            p.step(ev)
            rec(ev)
        rec.write_truth(0.0, 0.0, 0.0, 0.0)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        assert {s.encoding for s in schemas.values()} == {"jsonschema"}
        assert schemas["/scan"].name == "foxglove.LaserScan"
        assert schemas["/pose"].name == "foxglove.PoseInFrame"
        assert schemas["/truth/pose"].name == "foxglove.PoseInFrame"
        assert schemas["/tf"].name == "foxglove.FrameTransform"
        counts = summary.statistics.channel_message_counts
        by_topic = {summary.channels[c].topic: n for c, n in counts.items()}
        assert by_topic["/scan"] == by_topic["/odometry"] == by_topic["/pose"] == 10
        _, _, msg = next(reader.iter_messages(topics=["/scan"]))

    doc = json.loads(msg.data)
    for key in ("timestamp", "frame_id", "pose", "start_angle", "end_angle", "ranges"):
        assert key in doc
    assert doc["frame_id"] == "base_link" and len(doc["ranges"]) == 513
    q = doc["pose"]["orientation"]  # the push-broom mount: pitch -90 deg about y
    assert q["y"] == pytest.approx(-math.sqrt(0.5)) and q["w"] == pytest.approx(math.sqrt(0.5))


def _run_session(source, recorder_path, changes_at=None):
    session = Session(source, Params())
    manager = RecordingManager(session, recorder_path.parent)
    manager.start(path=recorder_path)
    session.start()
    deadline = time.monotonic() + 30
    changed = False
    while (not source.finished or (changes_at and not changed)) and time.monotonic() < deadline:
        if changes_at and not changed and session.pipeline.counts.scans >= changes_at:
            session.update_params({"ekf": {"r_theta": 0.001}, "laser": {"max_range_m": 2.0}})
            changed = True
        time.sleep(0.01)
    while session.backlog and time.monotonic() < deadline:
        time.sleep(0.01)
    # a change of an estimation parameter re-tunes the whole run: let it swap in
    while session.status()["retune"]["state"] == "running" and time.monotonic() < deadline:
        time.sleep(0.01)
    session.close()
    info = manager.stop()
    return session, info


def test_replay_reproduces_the_live_run_bit_for_bit(tmp_path):
    path = tmp_path / "live.mcap"
    source = ReplaySource(lambda: corridor_stream(30.0), speed=20.0)
    session, info = _run_session(source, path, changes_at=100)
    live = session.pipeline
    live.flush()
    assert info["dropped"] == 0 and info["by_topic"]["/param_change"] == 1
    assert info["by_topic"].get("/drive_command", 0) >= 1  # the session's own commands
    result = replay_fast(path)
    p = result.pipeline
    assert p.params.ekf.r_theta == 0.001 and p.params.laser.max_range_m == 2.0
    assert np.array_equal(p.trajectory.array, live.trajectory.array)
    assert np.array_equal(p.odometry_trajectory.array, live.odometry_trajectory.array)
    for name in ("xyz", "scan", "beam", "t", "range"):
        assert np.array_equal(p.map.field(name), live.map.field(name)), name
    assert p.counts.scans == live.counts.scans == 300
    # the EKF poses recorded live on /pose, one per odometry reading, are the live
    # trajectory's (slam adds a row after each wall update besides)
    poses = RecordingReader(path).ekf_poses()
    assert len(poses) == live.counts.odometry == 300
    rows = {tuple(r) for r in live.trajectory.array.tolist()}
    assert all(tuple(p) in rows for p in poses.tolist())


def test_params_file_retunes_and_wins_over_recorded_changes(tmp_path):
    path = tmp_path / "tune.mcap"
    with McapRecorder(path) as rec:
        for ev in corridor_stream(5.0):
            rec(ev)
        rec(ParamChange(5.0, {"laser": {"max_range_m": 3.5}}))
        for ev in corridor_stream(1.0):
            rec(ev)
    toml = tmp_path / "tune.toml"
    toml.write_text("[laser]\nmax_range_m = 1.5\n")
    override = load_params_file(toml)
    base, tuned = replay_fast(path), replay_fast(path, override)
    assert tuned.pipeline.params.laser.max_range_m == 1.5
    assert base.pipeline.params.laser.max_range_m == 3.5
    assert 0 < len(tuned.pipeline.map) < len(base.pipeline.map)
    assert tuned.pipeline.map.field("range").max() <= 1.5
    bad = tmp_path / "bad.json"
    bad.write_text('{"ekf": {"r_theta": -1}}')
    with pytest.raises(ValueError):
        load_params_file(bad)


RECORD_CHILD = textwrap.dedent(
    """
    import sys, time
    from server.io.recording import McapRecorder
    from server.sim.synthetic import corridor_stream
    rec = McapRecorder(sys.argv[1], chunk_bytes=64 * 1024, chunk_seconds=0.1)
    for i, ev in enumerate(corridor_stream(3600.0)):
        rec(ev)
        if i == 400:
            print("recording", flush=True)
        if i % 40 == 0:
            time.sleep(0.01)
    """
)


def test_a_recording_killed_with_sigkill_replays_up_to_its_last_chunk(tmp_path):
    path = tmp_path / "cut.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", RECORD_CHILD, str(path)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "recording"
        deadline = time.monotonic() + 20
        while path.stat().st_size < 150_000 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    reader = RecordingReader(path)
    events = list(reader.events())
    stats = reader.stats
    assert stats.truncated and stats.events == len(events) > 400
    assert "cut short" in stats.summary() and stats.bytes_read <= stats.file_bytes
    expected = corridor_stream(3600.0)
    assert all(ev == next(expected) for ev in events)  # an exact prefix, nothing garbled
    result = replay_fast(path)
    assert result.stats.truncated and result.pipeline.counts.scans >= len(events) // 4 - 1


def test_a_file_cut_mid_chunk_or_holding_garbage_reads_its_complete_chunks(tmp_path):
    path = tmp_path / "whole.mcap"
    events = list(corridor_stream(20.0))
    with McapRecorder(path, chunk_bytes=50_000, fsync=False) as rec:
        for ev in events:
            rec(ev)
    data = path.read_bytes()
    for cut in (len(data) // 3, len(data) // 2 + 17):
        bad = tmp_path / f"cut{cut}.mcap"
        bad.write_bytes(data[:cut] + b"\x00" * 4096)
        back = list(read_events(bad))
        assert 0 < len(back) < len(events) and back == events[: len(back)]
    with pytest.raises(RecordingError, match="not an MCAP"):
        (tmp_path / "junk.mcap").write_bytes(b"hello world, not mcap")
        RecordingReader(tmp_path / "junk.mcap")


def test_full_queue_blocks_then_counts_drops_never_silently(tmp_path):
    events = list(corridor_stream(10.0))
    path = tmp_path / "q.mcap"
    rec = McapRecorder(path, queue_size=2, put_timeout_s=0.0, fsync=False)
    for ev in events:
        rec(ev)
    counts = rec.close()
    assert counts.events + counts.dropped == len(events)
    assert counts.blocked >= counts.dropped
    assert len(list(read_events(path))) == counts.events
    # with the defaults a burst blocks briefly instead of dropping
    rec = McapRecorder(tmp_path / "ok.mcap", queue_size=16, fsync=False)
    for ev in events:
        rec(ev)
    assert rec.close().dropped == 0


def test_recorder_memory_stays_bounded(tmp_path):
    events = list(corridor_stream(50.0))  # 500 scans, ~10 MB of JSON
    rec = McapRecorder(tmp_path / "m.mcap", fsync=False)
    tracemalloc.start()
    for ev in events:
        rec(ev)
    rec.close()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 8e6


def test_recording_names_stay_inside_the_folder(tmp_path):
    assert recording_path(tmp_path, "run-1") == tmp_path.resolve() / "run-1.mcap"
    assert recording_path(tmp_path, "a.b_c.mcap").name == "a.b_c.mcap"
    assert recording_path(tmp_path, None).suffix == ".mcap"
    for bad in ("../x", "/etc/passwd", ".hidden", "a/b", "", "a..b", "x" * 101, "a\\b"):
        with pytest.raises(RecordingNameError):
            recording_path(tmp_path, bad)


def test_headless_record_session_records_an_autonomous_drive(tmp_path):
    session = Session(ReplaySource(lambda: corridor_stream(600.0), speed=5.0)).start()
    manager = RecordingManager(session, tmp_path)
    try:
        info = record_session(session, manager, 1.5, tmp_path / "headless.mcap")
    finally:
        session.close()
    assert info["recording"] is False and info["events"] > 100 and info["bytes"] > 0
    events = list(read_events(tmp_path / "headless.mcap"))
    assert len(events) == info["events"]
    commands = [e for e in events if isinstance(e, DriveCommand)]
    assert any(c.vx > 0 for c in commands)  # the navigator drove
    assert commands[-1].vx == commands[-1].vy == commands[-1].omega == 0.0  # and stopped


def test_rest_record_toggle(tmp_path):
    session = Session(ReplaySource(lambda: corridor_stream(600.0), speed=5.0)).start()
    app = create_app(session, RecordingManager(session, tmp_path / "rec"))
    try:
        with serve(app) as url:
            r = requests.post(f"{url}/api/recordings/start", json={"name": "../evil"}, timeout=5)
            assert r.status_code == 422 and "invalid recording name" in r.json()["error"]
            r = requests.post(f"{url}/api/recordings/start", json={"name": "lab1"}, timeout=5)
            assert r.status_code == 200 and r.json()["name"] == "lab1.mcap"
            again = requests.post(f"{url}/api/recordings/start", timeout=5)
            assert again.status_code == 409
            time.sleep(0.5)
            cur = requests.get(f"{url}/api/recordings", timeout=5).json()
            assert cur["current"]["recording"] is True and cur["current"]["name"] == "lab1.mcap"
            stop = requests.post(f"{url}/api/recordings/stop", timeout=5).json()
            assert stop["recording"] is False and stop["events"] > 0 and stop["dropped"] == 0
            assert requests.post(f"{url}/api/recordings/stop", timeout=5).status_code == 409
            listed = requests.get(f"{url}/api/recordings", timeout=5).json()
            assert [f["name"] for f in listed["recordings"]] == ["lab1.mcap"]
            assert listed["recordings"][0]["bytes"] == stop["bytes"]
    finally:
        session.close()
    assert not (tmp_path / "evil.mcap").exists()
    assert len(list(read_events(tmp_path / "rec" / "lab1.mcap"))) == stop["events"]


def test_replay_speed_can_change_mid_run():
    source = ReplaySource(lambda: corridor_stream(100.0), speed=1.0)
    session = Session(source).start()
    try:
        time.sleep(0.3)
        assert not source.finished and source.replayed < 100
        source.set_speed(None)
        deadline = time.monotonic() + 20
        while not source.finished and time.monotonic() < deadline:
            time.sleep(0.02)
        assert source.finished and source.replayed == 4000
        with pytest.raises(ValueError):
            source.set_speed(0.0)
    finally:
        session.close()


def test_trajectory_error_in_the_start_frame():
    t = np.linspace(0, 10, 101)
    est = np.column_stack([t, 0.1 * t, np.zeros_like(t), np.zeros_like(t)])
    # the truth: the same drive from world pose (2, 3, 90 deg), i.e. along +y
    truth = np.column_stack([t, 2 + 0 * t, 3 + 0.1 * t, np.full_like(t, math.pi / 2)])
    err = start_aligned_trajectory_error(est, truth)
    assert err["position_rms_m"] == pytest.approx(0.0, abs=1e-12)
    assert err["heading_rms_rad"] == pytest.approx(0.0, abs=1e-12)
    est[:, 2] += 0.3  # 0.3 m sideways everywhere but the start pose
    est[0, 2] = 0.0
    err = start_aligned_trajectory_error(est, truth)
    assert err["position_final_m"] == pytest.approx(0.3)
    assert err["position_max_m"] == pytest.approx(0.3)
    assert start_aligned_trajectory_error(est, np.zeros((0, 4))) is None


def test_replay_and_export_commands(tmp_path, capsys):
    path = tmp_path / "cmd.mcap"
    with McapRecorder(path) as rec:
        for ev in corridor_stream(10.0):
            rec(ev)
        for k in range(101):
            rec.write_truth(k * 0.1, 5.0 + 0.02 * k, 1.0, 0.0)
    args = Namespace(file=path, fast=True, viewer=False, speed=1.0, params=None, json=True)
    assert main_replay(args) == 0

    fig = json.loads(capsys.readouterr().out)
    assert fig["scans"] == 100 and fig["points"] > 40_000 and not fig["truncated"]
    assert fig["final_pose"]["x"] == pytest.approx(0.2 * 9.9)
    # scored on the smoothed trajectory (the default): its optimum is within a micrometre
    err = fig["trajectory_error"]["position_final_m"]
    assert err == pytest.approx(0.2 * 9.9 - 0.02 * 99, abs=1e-6)
    out = tmp_path / "map.ply"
    exp = Namespace(file=path, format="ply", out=out, voxel=0.1, params=None)
    assert main_export(exp) == 0
    printed = capsys.readouterr().out
    kept = int(printed.split(": ")[1].split(" of ")[0])
    assert 0 < kept < fig["points"] and f"of {fig['points']} map points" in printed
    assert len(PlyData.read(out)["vertex"].data) == kept
    missing = Namespace(file=tmp_path / "none.mcap", format="ply", out=out, voxel=None, params=None)
    assert main_export(missing) == 2


def test_paced_replay_through_a_session_prints_figures(tmp_path, capsys):
    path = tmp_path / "paced.mcap"
    with McapRecorder(path) as rec:
        for ev in corridor_stream(20.0):
            rec(ev)
    args = Namespace(file=path, fast=False, viewer=False, speed=100.0, params=None, json=True)
    assert main_replay(args) == 0

    fig = json.loads(capsys.readouterr().out)
    assert fig["scans"] == 200 and fig["final_pose"]["x"] == pytest.approx(0.2 * 19.9)


def test_recorder_refuses_to_overwrite(tmp_path):
    (tmp_path / "x.mcap").write_bytes(b"keep")
    with pytest.raises(RecordingError, match="cannot create"):
        McapRecorder(tmp_path / "x.mcap")
    assert (tmp_path / "x.mcap").read_bytes() == b"keep"
    assert os.path.getsize(tmp_path / "x.mcap") == 4


def test_the_shipped_sample_replays_with_its_truth():
    sample = ROOT / "recordings" / "sample_corridor.mcap"
    result = replay_fast(sample)
    fig = result.figures()
    assert not fig["truncated"] and fig["scans"] > 900 and fig["points"] > 500_000
    assert 90 < fig["duration_s"] < 200 and len(result.truth) > 900
    err = fig["trajectory_error"]
    assert 0.0 < err["position_rms_m"] < 1.0 and err["heading_rms_rad"] < 0.2
    assert 1e6 < sample.stat().st_size < 10e6
    # the live pipeline's EKF poses recorded on /pose are what the replay computes: to the
    # last bits of another numpy build than the one that recorded it (4e-16 m measured)
    np.testing.assert_allclose(
        RecordingReader(sample).ekf_poses(), result.pipeline.trajectory.array, rtol=0, atol=1e-9
    )


def test_events_after_close_are_counted_not_raised(tmp_path):
    rec = McapRecorder(tmp_path / "late.mcap", fsync=False)
    rec(DriveCommand(0.0, 0.0, 0.0, 0.0))
    counts = rec.close()
    rec(DriveCommand(1.0, 0.0, 0.0, 0.0))  # e.g. a session thread that raced the stop
    assert counts.events == 1 and counts.dropped == 1
    assert list(read_events(tmp_path / "late.mcap")) == [DriveCommand(0.0, 0.0, 0.0, 0.0)]


def test_a_recording_of_the_simulated_robot_holds_its_truth(tmp_path):
    """``record`` on the simulated robot (the sim-robot subprocess behind the real drivers)
    writes the robot's true pose on /truth/pose, in session time and the estimator's frame:
    it starts at the origin and follows the robot's own wheel odometry (the error profile
    ``seed`` moves the robot as its wheels say, up to the odometry's noise)."""
    out = tmp_path / "sim.mcap"
    proc = subprocess.run(
        [
            *(sys.executable, "-m", "server.app.cli.main", "record", "--duration", "4"),
            *("--out", str(out), "--api-port", str(free_port())),
        ],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.returncode == 0, proc.stderr
    reader = RecordingReader(out)
    truth = reader.truth()
    odo = np.array(
        [(e.t, e.x, e.y, e.phi) for e in reader.events() if isinstance(e, OdometryReading)]
    )
    assert reader.stats.truth == len(truth) >= 25  # 10 Hz for 4 s, less the start-up
    assert np.all(np.diff(truth[:, 0]) > 0)
    assert odo[0, 0] - 1.0 < truth[0, 0] and truth[-1, 0] < odo[-1, 0] + 1.0
    assert np.hypot(*truth[0, 1:3]) < 0.01 and abs(truth[0, 3]) < 0.01
    moved = np.hypot(*(truth[-1, 1:3] - truth[0, 1:3]))
    assert moved > 0.2, f"the robot moved only {moved:.3f} m"
    inside = (odo[:, 0] >= truth[0, 0]) & (odo[:, 0] <= truth[-1, 0])
    t = odo[inside, 0]
    x, y = np.interp(t, truth[:, 0], truth[:, 1]), np.interp(t, truth[:, 0], truth[:, 2])
    gap = np.hypot(odo[inside, 1] - x, odo[inside, 2] - y)
    assert gap.max() < 0.05, f"truth and odometry {gap.max():.3f} m apart"


def test_scans_standing_still_add_no_map_points_and_are_still_recorded(tmp_path):
    """Issue #12 item 4 through a session: standing still, only the first scan adds map
    points (``laser.skip_static_scans``), and the recording holds every scan as measured."""
    events = _standing_still(50)
    scans = [e for e in events if isinstance(e, LaserScan)]
    first = next(i for i, e in enumerate(events) if isinstance(e, LaserScan))
    path = tmp_path / "still.mcap"
    with McapRecorder(path, fsync=False) as recorder:
        source = ReplaySource(lambda: events, speed=None)
        session = Session(source, recorder=recorder).start()
        try:
            deadline = time.monotonic() + 60
            while not (source.finished and session.backlog == 0):
                assert time.monotonic() < deadline, session.status()["counts"]
                time.sleep(0.05)
            counts = session.status()["counts"]
        finally:
            session.close()
    # the last scan waits for the odometry after it (its de-skew), which never comes
    assert counts["scans"] == len(scans) - 1 == 49
    assert counts["scans_static"] == counts["scans"] - 1
    assert counts["points"] == len(run_pipeline(events[: first + 1]).map) > 400
    recorded = [e for e in read_events(path) if isinstance(e, LaserScan)]
    assert len(recorded) == len(scans)
    for got, sent in zip(recorded, scans, strict=True):
        np.testing.assert_array_equal(got.ranges_m, sent.ranges_m)
