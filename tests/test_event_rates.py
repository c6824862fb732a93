"""``rates_hz`` in the status: events per second by kind, decaying to 0 when a kind stops."""

import time

import pytest

from server.app.session import EventRates, Session
from server.app.sources.replay import ReplaySource
from server.sim.synthetic import corridor_stream


def test_a_steady_stream_reads_its_rate_and_a_stopped_one_decays_to_zero():
    rates = EventRates()
    for k in range(100):  # 10 Hz for 10 s
        rates.count("OdometryReading", k * 0.1)
    rates.count("ParamChange", 9.8)
    rates.count("ParamChange", 9.9)  # two changes 0.1 s apart: not a 10 Hz stream
    now = rates.snapshot(9.95)
    assert now["OdometryReading"] == pytest.approx(10.0, abs=0.4)
    assert now["ParamChange"] == pytest.approx(2.0)
    assert rates.snapshot(11.0)["OdometryReading"] == pytest.approx(6.67, abs=0.4)  # decaying
    later = rates.snapshot(9.9 + EventRates.WINDOW_S + 0.01)
    assert later == {"OdometryReading": 0.0, "ParamChange": 0.0}
    assert rates.snapshot(600.0) == {"OdometryReading": 0.0, "ParamChange": 0.0}


def test_the_first_second_reads_the_rate_not_a_third_of_it():
    rates = EventRates()
    for k in range(5):  # 10 Hz, 0.4 s so far
        rates.count("LaserScan", 100.0 + k * 0.1)
    assert rates.snapshot(100.45)["LaserScan"] == pytest.approx(5.0)  # 5 in the first 1 s
    for k in range(5, 20):
        rates.count("LaserScan", 100.0 + k * 0.1)
    assert rates.snapshot(101.95)["LaserScan"] == pytest.approx(10.0, abs=0.6)


def test_status_rates_of_a_session_whose_stream_ended_decay_to_zero():
    session = Session(ReplaySource(lambda: corridor_stream(1.0), speed=10.0)).start()
    try:
        session.update_params({"ekf": {"r_theta": 0.01}})
        assert session.status()["rates_hz"]["ParamChange"] > 0.0
        deadline = time.monotonic() + 10.0
        while any(session.status()["rates_hz"].values()):  # the stream is over: all decay
            assert time.monotonic() < deadline, session.status()["rates_hz"]
            time.sleep(0.1)
        assert {"ParamChange", "OdometryReading", "LaserScan"} <= set(session.status()["rates_hz"])
    finally:
        session.close()
