"""A short bounded load test: 15 REST clients for 10 s while driving manually.

Asserts the invariants, not the speed (benchmarks/load.py measures that): the drive
keep-alive never leaves more than 200 ms between commands, no event is lost from the
recording, every request is answered, and the robot stays connected.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARK = Path(__file__).resolve().parent.parent / "benchmarks" / "load.py"

pytestmark = pytest.mark.timeout(120)


def test_under_load_the_keepalive_holds_and_no_event_is_lost(tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            str(BENCHMARK),
            "--clients",
            "15",
            "--seconds",
            "10",
            "--folder",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=110,
        check=True,
    ).stdout
    fig = json.loads(out.strip().splitlines()[-1])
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


def test_map_downloads_while_driving_autonomously_keep_the_robot_on_time():
    """A short run of ``load.py --map-downloads``: the invariants, not the speed."""
    out = subprocess.run(
        [sys.executable, str(BENCHMARK), "--map-downloads", "--clients", "4", "--seconds", "14"],
        capture_output=True,
        text=True,
        timeout=110,
        check=True,
    ).stdout
    fig = json.loads(out.strip().splitlines()[-1])
    assert fig["errors"] == 0, fig["error_kinds"]
    assert fig["downloads"] >= 1 and fig["refused"] >= 1  # 4 clients from one address
    assert fig["stops"] >= 1 and fig["stop_latency_ms"]["max"] < 1000  # stopped, and soon
    assert fig["cruise_commands"] > 20
    assert fig["min_speed_ratio"] > 0.0  # no command zeroed by the dead-man while cruising
    assert fig["watchdog_stops"] == 0
