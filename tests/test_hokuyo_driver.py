"""The Hokuyo driver end to end against the SCIP emulator over real pseudo-terminals."""

from __future__ import annotations

import itertools
import os
import statistics
import threading
import time

import numpy as np
import pytest

from drivers.hokuyo import HokuyoDriver, HokuyoError, HokuyoScan, probe_laser
from drivers.sim.scip_emulator import (
    URG04LX_PARAMETERS,
    URG04LX_VERSION,
    ScipEmulator,
    default_scan_mm,
)

STEP_RAD = 2 * np.pi / 1024


def _expected_m(mm: np.ndarray) -> np.ndarray:
    return np.where(mm <= 19, np.nan, mm / 1000.0)


def _wait_for(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def _drain(driver: HokuyoDriver) -> None:
    while driver.get_scan(0.0) is not None:
        pass


@pytest.fixture
def emulator(tmp_path):
    em = ScipEmulator(link_path=tmp_path / "ttyACM0")
    yield em
    em.close()


class CountingScene:
    """A scan source whose every scan differs: range[i] = 1000 + i + 10 * n (mm)."""

    def __init__(self) -> None:
        self.n = 0
        self.lock = threading.Lock()

    def __call__(self) -> tuple[np.ndarray, int]:
        with self.lock:
            self.n += 1
            n = self.n
        ranges = 1000 + np.arange(682, dtype=np.int64) + 10 * n
        ranges[100:105] = [0, 1, 7, 19, 16]
        return ranges, 5000 + 100 * n


def test_handshake_reads_identity_parameters_and_state(emulator):
    with HokuyoDriver(emulator.device_path) as driver:
        info = driver.open()
        assert info.version == URG04LX_VERSION
        assert info.parameters == URG04LX_PARAMETERS
        assert info.status.laser_on is False
        assert info.status.sensor_status == "Sensor works well."
    assert emulator.received[:6] == [b"QT", b"SCIP2.0", b"VV", b"PP", b"II", b"BM"]
    assert emulator.received[-1] == b"QT"


def test_md_scans_arrive_at_10_hz_with_the_right_values(emulator):
    with HokuyoDriver(emulator.device_path) as driver:
        driver.start()
        scans = [driver.get_scan(1.0) for _ in range(11)]
    assert all(isinstance(s, HokuyoScan) for s in scans)
    periods = [b.host_time_s - a.host_time_s for a, b in itertools.pairwise(scans)]
    assert statistics.median(periods) == pytest.approx(0.1, abs=0.02)
    stamps = [s.timestamp_ms for s in scans]
    assert [b - a for a, b in itertools.pairwise(stamps)] == [100] * 10
    expected = _expected_m(default_scan_mm())
    for s in scans:
        assert (s.first_step, s.last_step) == (44, 725)
        np.testing.assert_array_equal(s.ranges_m, expected)
        assert s.ranges_m.dtype == np.float64
    angles = scans[0].angles_rad
    assert angles[0] == pytest.approx((44 - 384) * STEP_RAD)
    assert angles[384 - 44] == 0.0
    assert angles[-1] == pytest.approx((725 - 384) * STEP_RAD)
    assert b"MD0044072501000" in emulator.received


def test_each_scan_carries_its_own_values_and_error_codes_become_nan(tmp_path):
    scene = CountingScene()
    with (
        ScipEmulator(scene) as em,
        HokuyoDriver(em.device_path, first_step=100, last_step=400) as driver,
    ):
        driver.start()
        scans = [driver.get_scan(1.0) for _ in range(5)]
    for s in scans:
        n = (s.timestamp_ms - 5000) // 100
        expected = (1000 + np.arange(682) + 10 * n)[100 - 44 : 400 - 44 + 1] / 1000.0
        expected[100 - 56 : 105 - 56] = np.nan
        np.testing.assert_array_equal(s.ranges_m, expected)
        assert (s.first_step, s.last_step) == (100, 400)
        assert s.angles_rad[0] == pytest.approx((100 - 384) * STEP_RAD)


def test_gd_polling_mode(emulator):
    with HokuyoDriver(emulator.device_path, mode="gd", cluster=2) as driver:
        driver.start()
        scans = [driver.get_scan(1.0) for _ in range(4)]
    assert all(s is not None for s in scans)
    stamps = [s.timestamp_ms for s in scans]
    assert [b - a for a, b in itertools.pairwise(stamps)] == [100] * 3
    mm = default_scan_mm().reshape(-1, 2)
    grouped = np.array([g[g > 19].min() if (g > 19).any() else g[0] for g in mm])
    np.testing.assert_array_equal(scans[0].ranges_m, _expected_m(grouped))
    assert scans[0].angles_rad[0] == pytest.approx((44.5 - 384) * STEP_RAD)
    assert emulator.received.count(b"GD0044072502") >= 4


def test_callback_delivery(emulator):
    got: list[HokuyoScan] = []
    with HokuyoDriver(emulator.device_path, on_scan=got.append) as driver:
        driver.start()
        assert _wait_for(lambda: len(got) >= 3, 2.0)
        assert driver.get_scan(0.05) is None
    assert driver.stats.scans >= 3


def test_a_corrupted_line_drops_the_scan_and_counts_it(emulator):
    with HokuyoDriver(emulator.device_path) as driver:
        driver.start()
        assert driver.get_scan(1.0) is not None
        emulator.corrupt_next_scans(2)
        assert _wait_for(lambda: driver.stats.bad_scans == 2, 2.0)
        time.sleep(0.25)
        stats = driver.stats
        scans = []
        while (s := driver.get_scan(0.0)) is not None:
            scans.append(s)
    assert stats.bad_scans == 2
    assert stats.reconnects == 0
    expected = _expected_m(default_scan_mm())
    for s in scans:
        np.testing.assert_array_equal(s.ranges_m, expected)
    stamps = [s.timestamp_ms for s in scans]
    gaps = [b - a for a, b in itertools.pairwise(stamps)]
    assert 300 in gaps or stamps[0] >= 300


def test_garbage_between_replies_is_skipped(emulator):
    with HokuyoDriver(emulator.device_path) as driver:
        driver.start()
        assert driver.get_scan(1.0) is not None
        emulator.inject(b"\x00\xffjunk\n\nmore junk\n")
        emulator.inject(b"MD0044072501000\n99b\nshort\n\n")
        assert _wait_for(lambda: driver.stats.resyncs >= 2, 2.0)
        _drain(driver)
        later = [driver.get_scan(1.0) for _ in range(3)]
        stats = driver.stats
    # the junk reply is skipped, "more junk" before the next echo is cut off (that scan is
    # kept), the well-framed reply with a broken line is a bad scan
    assert (stats.resyncs, stats.bad_scans, stats.reconnects) == (2, 1, 0)
    for s in later:
        np.testing.assert_array_equal(s.ranges_m, _expected_m(default_scan_mm()))


def test_random_garbage_never_stops_the_stream(emulator):
    rng = np.random.default_rng(11)
    with HokuyoDriver(emulator.device_path) as driver:
        driver.start()
        for _ in range(10):
            emulator.inject(rng.integers(0, 256, int(rng.integers(1, 200)), np.uint8).tobytes())
            time.sleep(0.05)
        time.sleep(0.3)
        _drain(driver)
        later = [driver.get_scan(1.0) for _ in range(3)]
        stats = driver.stats
    assert stats.reconnects == 0
    assert stats.resyncs + stats.bad_scans >= 1
    for s in later:
        np.testing.assert_array_equal(s.ranges_m, _expected_m(default_scan_mm()))


def test_unplug_and_replug_reconnects_and_redoes_the_handshake(emulator):
    with HokuyoDriver(
        emulator.device_path, scan_timeout_s=0.5, reconnect_min_s=0.05, reconnect_max_s=0.2
    ) as driver:
        driver.start()
        assert driver.get_scan(1.0) is not None
        emulator.unplug()
        time.sleep(0.5)
        assert driver.running
        assert isinstance(driver.last_error, HokuyoError)
        assert str(emulator.device_path) in str(driver.last_error)
        emulator.replug()
        assert _wait_for(lambda: driver.stats.reconnects == 1, 3.0)
        _drain(driver)
        after = driver.get_scan(1.0)
        assert after is not None
        assert after.timestamp_ms < 1000  # the replugged device's clock restarted
    after_replug = emulator.received
    assert after_replug[:7] == [b"QT", b"SCIP2.0", b"VV", b"PP", b"II", b"BM", b"MD0044072501000"]
    assert after_replug[-1] == b"QT"


def test_qt_is_sent_on_close_and_the_thread_ends(emulator):
    driver = HokuyoDriver(emulator.device_path)
    driver.start()
    assert driver.get_scan(1.0) is not None
    driver.close()
    assert not driver.running
    assert emulator.received[-1] == b"QT"
    assert not any(t.name.startswith("hokuyo") for t in threading.enumerate())


def test_stop_then_start_again(emulator):
    with HokuyoDriver(emulator.device_path) as driver:
        driver.start()
        assert driver.get_scan(1.0) is not None
        driver.stop()
        assert emulator.received[-1] == b"QT"
        _drain(driver)
        assert driver.get_scan(0.3) is None
        driver.start()
        assert driver.get_scan(1.0) is not None
        assert driver.stats.resyncs == 0


def test_a_full_queue_drops_the_oldest_scans(emulator):
    with HokuyoDriver(emulator.device_path, queue_size=2) as driver:
        driver.start()
        assert _wait_for(lambda: driver.stats.scans >= 5, 2.0)
        first, second = driver.get_scan(0.0), driver.get_scan(0.0)
        stats = driver.stats
    assert stats.dropped >= 3
    assert first is not None and second is not None
    assert second.timestamp_ms - first.timestamp_ms == 100


def test_open_on_a_silent_pty_times_out():
    master, slave = os.openpty()
    try:
        t0 = time.monotonic()
        with pytest.raises(HokuyoError, match=r"no reply to 'SCIP2\.0'"):
            HokuyoDriver(os.ttyname(slave), command_timeout_s=0.3).open()
        assert time.monotonic() - t0 < 1.5
    finally:
        os.close(master)
        os.close(slave)


def test_bad_port_and_bad_steps_raise_hokuyo_error(emulator, tmp_path):
    missing = str(tmp_path / "nothing")
    with pytest.raises(HokuyoError, match="nothing"):
        HokuyoDriver(missing).open()
    with pytest.raises(HokuyoError, match="outside the field"):
        HokuyoDriver(emulator.device_path, first_step=10).open()
    with pytest.raises(HokuyoError, match="mode"):
        HokuyoDriver(emulator.device_path, mode="xx")  # type: ignore[arg-type]


def test_probe_laser_returns_the_contract(emulator):
    result = probe_laser(emulator.device_path)
    assert set(result) == {
        "vendor",
        "product",
        "firmware",
        "serial",
        "dmin_mm",
        "dmax_mm",
        "ares",
        "amin",
        "amax",
        "afrt",
        "scan_rpm",
        "scan",
    }
    assert set(result["scan"]) == {"first_step", "last_step", "timestamp_ms", "ranges_m"}
    assert result["vendor"] == "Hokuyo Automatic Co.,Ltd."
    assert result["product"] == "SOKUIKI Sensor URG-04LX"
    assert result["firmware"] == "3.1.04(02/Aug./2007)"
    assert result["serial"] == "H0706400"
    assert (result["dmin_mm"], result["dmax_mm"], result["ares"]) == (20, 5600, 1024)
    assert (result["amin"], result["amax"], result["afrt"], result["scan_rpm"]) == (
        44,
        725,
        384,
        600,
    )
    scan = result["scan"]
    assert (scan["first_step"], scan["last_step"]) == (44, 725)
    assert isinstance(scan["timestamp_ms"], int)
    mm = default_scan_mm()
    assert scan["ranges_m"] == [None if v <= 19 else v / 1000.0 for v in mm]
    assert None in scan["ranges_m"]
    assert b"GD0044072501" in emulator.received
    assert emulator.received[-1] == b"QT"


def test_probe_laser_on_a_silent_pty_raises_within_the_timeout():
    master, slave = os.openpty()
    try:
        name = os.ttyname(slave)
        t0 = time.monotonic()
        with pytest.raises(HokuyoError) as info:
            probe_laser(name, timeout_s=3.0)
        elapsed = time.monotonic() - t0
    finally:
        os.close(master)
        os.close(slave)
    assert 2.5 <= elapsed <= 3.6
    assert name in str(info.value)
    assert "SCIP2.0" in str(info.value)
