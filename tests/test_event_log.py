"""The session's event history gives back every event equal, scans compacted losslessly."""

import math

import numpy as np

from server.core.event_log import NAN_CODE, EventLog, encode_ranges
from server.core.events import HeadingReading, LaserScan, OdometryReading, ParamChange
from server.sim.synthetic import STEP_RAD, corridor_stream

ANGLES = (np.arange(44, 726) - 384) * STEP_RAD


def _scan(t: float, ranges: np.ndarray) -> LaserScan:
    return LaserScan(t, ANGLES, ranges, 0.1 / 1024, 0.1)


def test_events_come_back_equal_and_scans_compact():
    events = list(corridor_stream(3.0))
    rng = np.random.default_rng(3)
    mm = rng.integers(20, 5600, ANGLES.size)
    urg = np.where(mm < 25, np.nan, mm / 1000.0)  # the Hokuyo driver's arithmetic
    rest = np.round(rng.uniform(0.02, 5.6, ANGLES.size), 4)  # the Robotino's /data/scan0
    odd = rng.uniform(0.02, 5.6, ANGLES.size)  # no fixed point: kept as float64
    events += [
        _scan(10.0, urg),
        _scan(10.1, rest),
        _scan(10.2, odd),
        _scan(10.3, np.full(ANGLES.size, np.inf)),
        OdometryReading(10.4, 1.0, 2.0, 0.5, 0.1, 0.0, 0.0, 7),
        HeadingReading(10.5, math.nan, 0.0, 0.0, 0, False),
        ParamChange(10.6, {"ekf": {"r_theta": 0.01}}),
    ]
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
    # corridor scans (513 beams) and the URG's share one angle array; 2 B per beam
    scans = [e for e in back if isinstance(e, LaserScan)]
    assert scans[0].angles is scans[1].angles
    assert encode_ranges(urg)[0].dtype == np.uint16 and encode_ranges(urg)[1] == 1000.0
    assert encode_ranges(urg)[0][np.isnan(urg)].tolist() == [NAN_CODE] * np.isnan(urg).sum()
    assert encode_ranges(rest)[1] == 10000.0
    assert encode_ranges(odd)[1] == 0.0 and encode_ranges(odd)[0].dtype == np.float64
    assert encode_ranges(np.array([-0.0, 1.0]))[1] == 0.0  # -0.0 must not come back +0.0


def test_nbytes_counts_two_bytes_per_beam():
    log = EventLog()
    ranges = (np.arange(ANGLES.size) + 100) / 1000.0  # mm, as the URG gives them
    for k in range(10):
        log.append(_scan(k * 0.1, ranges))
    assert log.nbytes == ANGLES.nbytes + 10 * 2 * ANGLES.size
