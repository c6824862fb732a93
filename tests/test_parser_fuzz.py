"""Hypothesis fuzzing of the parsers not covered by the codec property tests: the Robotino
REST client's JSON answers (served over real HTTP by the REST emulator) and the MCAP
recording reader (damaged files). (SCIP 2.0 and NorthStar 2 codecs: test_scip_codec.py,
test_ns2_protocol.py.)

Properties: a parser either returns well-typed, finite values or raises its module's own
error (:class:`RobotinoError`, :class:`RecordingError`); nothing else escapes, nothing hangs.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from drivers.robotino_rest import Odometry, Power, RestScan, RobotinoClient, RobotinoError
from drivers.sim.kinematic_robot import KinematicRobot
from drivers.sim.rest_emulator import RestEmulator
from server.core.events import DriveCommand, IrReading, OdometryReading
from server.io.recording import McapRecorder, RecordingError, RecordingReader

FUZZ = settings(
    max_examples=150,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    database=None,
)

numbers = st.one_of(
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(),
)
json_values = st.recursive(
    st.none() | numbers | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=12) | st.dictionaries(st.text(max_size=10), inner),
    max_leaves=30,
)
odometry_like = st.lists(numbers, min_size=6, max_size=8)
floats_like = st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=6, max_size=10)
scan_like = st.fixed_dictionaries(
    {
        "seq": numbers,
        "stamp": numbers,
        "angle_min": numbers,
        "angle_max": numbers,
        "angle_increment": numbers,
        "time_increment": numbers,
        "scan_time": numbers,
        "range_min": numbers,
        "range_max": numbers,
        "ranges": st.lists(numbers, max_size=20),
    }
)
bodies = st.one_of(
    json_values.map(lambda v: json.dumps(v).encode()),  # NaN/Infinity literals included
    odometry_like.map(lambda v: json.dumps(v).encode()),
    floats_like.map(lambda v: json.dumps([*v[:6], 7]).encode()),
    floats_like.map(lambda v: json.dumps(v[:9]).encode()),
    scan_like.map(lambda v: json.dumps(v).encode()),
    st.binary(max_size=64),
)
PATHS = {
    "/data/odometry": "odometry",
    "/data/distancesensorarray": "distances",
    "/data/bumper": "bumper",
    "/data/powermanagement": "power",
    "/data/scan0": "scan0",
}


@pytest.fixture(scope="module")
def served():
    """A REST emulator whose read routes all serve ``body[0]``, and a client on it."""
    body = [b"{}"]
    emu = RestEmulator(KinematicRobot()).start()
    for path in PATHS:
        emu.routes[path] = {"GET": lambda m, b: (200, body[0], "application/json")}
    client = RobotinoClient(emu.url, timeout_s=2.0)
    yield body, client
    client.close()
    emu.close()


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


@FUZZ
@given(payload=bodies, path=st.sampled_from(sorted(PATHS)))
@example(payload=b"[NaN, 0, 0, 0, 0, 0, 1]", path="/data/odometry")
@example(payload=b"[0, 0, 0, 1e999, 0, 0, 1]", path="/data/odometry")
@example(payload=b"[Infinity, 0, 0, 0, 0, 0, 0, 0, 0]", path="/data/distancesensorarray")
@example(payload=b'{"voltage": NaN}', path="/data/powermanagement")
def test_rest_client_returns_finite_typed_values_or_raises_its_error(served, payload, path):
    body, client = served
    body[0] = payload
    try:
        value = getattr(client, PATHS[path])()
    except RobotinoError as exc:
        assert exc.url.endswith(path) and exc.cause
        return
    if isinstance(value, Odometry):
        assert _finite(value.x, value.y, value.phi, value.vx, value.vy, value.omega)
        assert isinstance(value.seq, int)
    elif isinstance(value, Power):
        assert all(v is None or math.isfinite(v) for v in (value.voltage, value.current))
    elif isinstance(value, RestScan):
        assert _finite(value.angle_min, value.angle_increment, value.scan_time)
        assert not np.isinf(value.ranges).any()  # NaN only where the robot sent 0
    elif isinstance(value, bool):
        assert path == "/data/bumper"
    else:
        assert len(value) == 9 and _finite(*value)


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> bytes:
    path = tmp_path_factory.mktemp("rec") / "good.mcap"
    with McapRecorder(path, chunk_seconds=0.05, fsync=False) as rec:
        for i in range(60):
            t = i * 0.02
            rec(OdometryReading(t, 0.01 * i, 0.0, 0.0, 0.5, 0.0, 0.0, i))
            rec(IrReading(t, (0.3,) * 9))
            rec(DriveCommand(t, 0.2, 0.0, 0.0))
    data = path.read_bytes()
    events = list(RecordingReader(path).events())
    assert len(events) == 180
    return data


@FUZZ
@given(data=st.data())
def test_damaged_recordings_yield_events_or_recording_errors(recording, tmp_path, data):
    raw = bytearray(recording)
    for _ in range(data.draw(st.integers(1, 8), label="edits")):
        kind = data.draw(st.sampled_from(["flip", "cut", "insert", "zero"]), label="kind")
        pos = data.draw(st.integers(0, max(0, len(raw) - 1)), label="pos")
        if kind == "flip":
            raw[pos] ^= data.draw(st.integers(1, 255), label="mask")
        elif kind == "cut":
            del raw[pos:]
        elif kind == "insert":
            raw[pos:pos] = data.draw(st.binary(min_size=1, max_size=32), label="garbage")
        else:
            raw[pos : pos + 16] = bytes(len(raw[pos : pos + 16]))
        if not raw:
            break
    path = Path(tmp_path) / "damaged.mcap"
    path.write_bytes(bytes(raw))
    try:
        reader = RecordingReader(path)
        events = list(reader.events())
    except RecordingError as exc:
        assert str(exc)
        return
    assert len(events) <= 180 + 32  # never invents more than an edit could hold
    for e in events:
        assert math.isfinite(e.t)
