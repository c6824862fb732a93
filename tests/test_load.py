"""A short bounded load test: 15 REST clients for 10 s while driving manually.

Asserts the invariants, not the speed (benchmarks/load.py measures that): the drive
keep-alive never leaves more than 200 ms between commands, no event is lost from the
recording, every request is answered, and the robot stays connected.
"""

import pytest

from benchmarks.load import run_load

pytestmark = pytest.mark.timeout(120)


def test_under_load_the_keepalive_holds_and_no_event_is_lost(tmp_path):
    fig = run_load(clients=15, duration_s=10.0, folder=tmp_path)
    assert fig["errors"] == 0, fig["error_kinds"]
    assert fig["requests"] > 100
    assert fig["keepalive_sends"] >= 80  # ~10 per second for 9.5 s
    assert fig["keepalive_max_ms"] < 200.0, fig
    assert fig["watchdog_stops"] == 0
    assert fig["robot_ok"]
    assert fig["events_consumed"] > 300
    assert fig["events_lost"] == 0 and fig["events_dropped"] == 0, fig
    assert fig["events_recorded"] == fig["events_consumed"]
    assert (
        fig["drive_refreshes"] >= 10
    )  # the drive path was exercised (its rate is the benchmark's)
