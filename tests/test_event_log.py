"""The session's event history gives back every event equal, scans compacted losslessly."""

import math

import numpy as np

from server.core.event_log import BLOCK, NAN_CODE, EventLog, encode_ranges
from server.core.events import (
    BumperReading,
    DriveCommand,
    HeadingReading,
    LaserScan,
    OdometryReading,
    ParamChange,
)
from server.sim.synthetic import STEP_RAD, corridor_stream

ANGLES = (np.arange(44, 726) - 384) * STEP_RAD


def _scan(t: float, ranges: np.ndarray) -> LaserScan:
    return LaserScan(t, ANGLES, ranges, 0.1 / 1024, 0.1)


def test_events_come_back_equal_and_scans_compact():
    events = list(corridor_stream(30.0))  # 1,200 events: a sealed block and an open one
    assert len(events) > BLOCK
    rng = np.random.default_rng(3)
    mm = rng.integers(20, 5600, ANGLES.size)
    urg = np.where(mm < 25, np.nan, mm / 1000.0)  # the Hokuyo driver's arithmetic
    rest = np.round(rng.uniform(0.02, 5.6, ANGLES.size), 4)  # the Robotino's /data/scan0
    odd = rng.uniform(0.02, 5.6, ANGLES.size)  # no fixed point: kept as float64
    special = [
        _scan(10.0, urg),
        _scan(10.1, rest),
        _scan(10.2, odd),
        _scan(10.3, np.full(ANGLES.size, np.inf)),
        OdometryReading(10.4, 1.0, 2.0, 0.5, 0.1, 0.0, 0.0, 7),
        HeadingReading(10.5, math.nan, 0.0, 0.0, 0, False),
        ParamChange(10.6, {"ekf": {"r_theta": 0.01}}),
        BumperReading(10.7, True),
        DriveCommand(10.8, 0.1, -0.2, 0.3),
    ]
    events[500:500] = special  # in the first block, sealed
    events += special  # and in the open block
    log = EventLog()
    for ev in events:
        log.append(ev)
    back = list(log.events())
    assert len(log) == len(events) and len(back) == len(events)
    for a, b in zip(events, back, strict=True):
        assert type(a) is type(b)
        if isinstance(a, HeadingReading):  # NaN != NaN: compare the fields' bits
            assert repr(a) == repr(b)
        else:
            assert a == b
    assert list(log.events(len(events) - 2)) == events[-2:]
    assert list(log.events(BLOCK - 3, BLOCK + 2)) == events[BLOCK - 3 : BLOCK + 2]
    assert type(back[504].seq) is int and type(back[507].pressed) is bool
    # corridor scans (513 beams) and the URG's share one angle array; 2 B per beam
    scans = [e for e in back if isinstance(e, LaserScan)]
    assert scans[0].angles is scans[1].angles
    assert encode_ranges(urg)[0].dtype == np.uint16 and encode_ranges(urg)[1] == 1000.0
    assert encode_ranges(urg)[0][np.isnan(urg)].tolist() == [NAN_CODE] * np.isnan(urg).sum()
    assert encode_ranges(rest)[1] == 10000.0
    assert encode_ranges(odd)[1] == 0.0 and encode_ranges(odd)[0].dtype == np.float64
    assert encode_ranges(np.array([-0.0, 1.0]))[1] == 0.0  # -0.0 must not come back +0.0


def test_nbytes_counts_two_bytes_per_beam_and_a_row_per_small_event():
    log = EventLog()
    ranges = (np.arange(ANGLES.size) + 100) / 1000.0  # mm, as the URG gives them
    for k in range(BLOCK // 2):
        log.append(_scan(k * 0.1, ranges))
        log.append(OdometryReading(k * 0.1, 1.0, 2.0, 0.5, 0.1, 0.0, 0.0, k))
    assert log.nbytes == (
        ANGLES.nbytes  # once
        + BLOCK  # the kind of each event
        + BLOCK // 2 * (2 * ANGLES.size + 3 * 8 + 4 + 8 + 8)  # codes, row, angles, scale, bound
        + 8  # the first bound
        + BLOCK // 2 * 8 * 8  # the odometry rows
    )
