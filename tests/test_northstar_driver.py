"""The NorthStar 2 driver against the protocol emulator over real pseudo-terminals."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterator

import pytest
import serial

from drivers import ns2_protocol as p
from drivers.northstar import NorthStarDriver, NorthStarPose, probe_northstar
from drivers.ns2_protocol import NorthStarError
from drivers.sim.northstar_emulator import DEFAULT_MEASUREMENT, HARDWARE, SOFTWARE
from drivers.sim.northstar_emulator import NorthStarEmulator as Emulator
from drivers.sim.northstar_model import NorthStarMeasurement, NorthStarModel, NorthStarRoom

# int16/32767 spot coordinates: pose error ~ 1e-4 m, heading ~ 6e-4 rad at separation 0.1
POS_TOL = 1e-3
ANG_TOL = 2e-3


@pytest.fixture
def emulator() -> Iterator[Emulator]:
    em = Emulator(ceiling_m=2.8)
    yield em
    em.close()


@pytest.fixture
def driver(emulator: Emulator) -> Iterator[NorthStarDriver]:
    drv = NorthStarDriver(emulator.device_path, room=3, ceiling_m=2.8, timeout_s=1.5)
    drv.start()
    yield drv
    drv.close()


def fresh_pose(drv: NorthStarDriver, timeout_s: float = 2.0) -> NorthStarPose:
    """A pose decoded after this call (skips poses already queued)."""
    t0 = time.monotonic()
    while True:
        pose = drv.read(timeout_s=timeout_s)
        if pose.host_time_s > t0 + 0.11:  # one report period after the change
            return pose


def test_start_up_sequence_is_the_daemons(emulator: Emulator, driver: NorthStarDriver) -> None:
    reqs = emulator.requests()
    assert [r[0].tag for r in reqs] == [
        p.GET_PARAMS,
        p.SET_PARAMS,
        p.GET_PARAMS,
        p.SET_PARAMS,
        p.GET_PARAMS,
        p.SET_PARAMS,
    ]
    assert reqs[0][0].children == (p.Tlv(p.HW_VERSION),)
    assert reqs[1][0].children == (p.Tlv(p.REPORT_AUTO, b""),)
    asked = [c.tag for c in reqs[2][0].children]
    assert asked[:7] == [
        p.HW_VERSION,
        p.SW_VERSION,
        p.PROTOCOL_VERSION,
        p.DATE_TIME,
        p.NUMBER_RECEPTORS,
        p.MAX_NUMBER_SPOTS,
        p.SERIAL_NUMBER,
    ]
    set_spots = reqs[3][0].children
    assert set_spots[0] == p.u8(p.NUMBER_SPOTS, 6)
    assert p.decode_spot_ids(set_spots[1]) == (3025, 3925, 3125, 4025, 3225, 4125)
    assert reqs[5][0].children == (p.Tlv(p.REPORT_AUTO, b"\x01"),)
    assert emulator.auto_report is True
    info = driver.info
    assert info is not None
    assert (info.hardware, info.software, info.baudrate) == (HARDWARE, SOFTWARE, 115200)
    assert info.serial_number == "0052534c414d" and info.receptors == 1 and info.max_spots == 10
    assert info.spot_ids == p.DAEMON_SPOT_IDS


def test_baud_search_keeps_the_speed_that_answers_hw_version() -> None:
    with Emulator(baudrate=19200) as em:
        with NorthStarDriver(em.device_path, timeout_s=0.9) as drv:
            assert drv.info is not None and drv.info.baudrate == 19200
            assert fresh_pose(drv).ok
        # the requests sent at 115200 and 57600 never reached the device's decoder
        reqs = em.requests()
        assert reqs[0][0].children == (p.Tlv(p.HW_VERSION),)
        assert [r[0].tag for r in reqs[:6]] == [2, 1, 2, 1, 2, 1]


def test_decoded_poses_match_the_emulated_measurement(
    emulator: Emulator, driver: NorthStarDriver
) -> None:
    pose = fresh_pose(driver)
    m = DEFAULT_MEASUREMENT
    assert pose.ok and pose.room == 3 and pose.spots_visible == 2
    assert pose.magnitudes == m.magnitudes
    assert pose.x_m == pytest.approx(m.x, abs=POS_TOL)
    assert pose.y_m == pytest.approx(m.y, abs=POS_TOL)
    assert pose.theta_rad == pytest.approx(m.theta, abs=ANG_TOL)
    target = NorthStarMeasurement(-2.9, -1.1, 0.7, 2, (1500, 1800), 3, True)
    emulator.set_measure(lambda: target)
    pose = fresh_pose(driver)
    assert (pose.x_m, pose.y_m) == pytest.approx((-1.1, 0.7), abs=POS_TOL)
    assert pose.theta_rad == pytest.approx(-2.9, abs=ANG_TOL)
    assert pose.magnitudes == (1500, 1800)
    assert driver.latest() is not None and driver.stats.reports >= 2


def test_sensor_model_through_emulator_and_driver(emulator: Emulator) -> None:
    model = NorthStarModel([NorthStarRoom(4, 1.0, 1.0, 0.5, 2.8, 4.0)], seed=5)
    sent: list[NorthStarMeasurement] = []

    def measure() -> NorthStarMeasurement:
        sent.append(model.measure(2.0, 1.5, 1.0))
        return sent[-1]

    emulator.set_measure(measure)
    with NorthStarDriver(emulator.device_path, room=None, timeout_s=1.5) as drv:
        pose = fresh_pose(drv)
    m = next(s for s in sent if s.magnitudes == pose.magnitudes)
    assert pose.room == 4 and pose.ok
    assert (pose.x_m, pose.y_m) == pytest.approx((m.x, m.y), abs=POS_TOL)
    assert math.remainder(pose.theta_rad - m.theta, 2 * math.pi) == pytest.approx(0, abs=ANG_TOL)


def test_bad_frames_are_dropped_and_counted(emulator: Emulator, driver: NorthStarDriver) -> None:
    fresh_pose(driver)
    before = driver.stats.bad_frames
    emulator.corrupt_next_frame()
    emulator.send_garbage(bytes([0x01, 0x02, 0xAA, 0x09, 0x00, 0x33]))  # a cut frame
    deadline = time.monotonic() + 2.0
    while driver.stats.bad_frames < before + 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert driver.stats.bad_frames == before + 2
    pose = fresh_pose(driver)
    assert pose.ok and pose.x_m == pytest.approx(DEFAULT_MEASUREMENT.x, abs=POS_TOL)


def test_room_selection(emulator: Emulator, driver: NorthStarDriver) -> None:
    emulator.set_measure(lambda: NorthStarMeasurement(1.0, 0.4, 0.3, 2, (2000, 2100), 4, True))
    pose = fresh_pose(driver)
    assert not pose.ok and pose.room == 3 and pose.magnitudes == (0, 0)  # room 3 unseen
    driver.set_room(4)
    pose = fresh_pose(driver)
    assert pose.ok and pose.room == 4 and pose.x_m == pytest.approx(0.4, abs=POS_TOL)
    driver.set_room(None)
    pose = fresh_pose(driver)
    assert pose.ok and pose.room == 4 and pose.theta_rad == pytest.approx(1.0, abs=ANG_TOL)
    with pytest.raises(NorthStarError):
        driver.set_room(6)


def test_magnitude_threshold(emulator: Emulator, driver: NorthStarDriver) -> None:
    emulator.set_measure(lambda: NorthStarMeasurement(0.5, 0.2, 0.1, 2, (199, 150), 3, True))
    pose = fresh_pose(driver)
    assert not pose.ok and pose.spots_visible == 0
    assert (pose.x_m, pose.y_m, pose.theta_rad) == (0.0, 0.0, 0.0)
    assert pose.magnitudes == (199, 150)
    emulator.set_measure(lambda: NorthStarMeasurement(0.5, 0.2, 0.1, 2, (150, 200), 3, True))
    pose = fresh_pose(driver)
    assert pose.ok and pose.spots_visible == 2 and pose.x_m == pytest.approx(0.2, abs=POS_TOL)
    emulator.set_measure(lambda: None)
    pose = fresh_pose(driver)
    assert not pose.ok and pose.magnitudes == (0, 0)


def test_ceiling_height_scales_the_pose(emulator: Emulator, driver: NorthStarDriver) -> None:
    driver.set_ceiling(1.4)  # half the emulator's 2.8 m: k halves, x and y double
    pose = fresh_pose(driver)
    assert pose.x_m == pytest.approx(2 * DEFAULT_MEASUREMENT.x, abs=2 * POS_TOL)
    assert pose.theta_rad == pytest.approx(DEFAULT_MEASUREMENT.theta, abs=ANG_TOL)


def test_far_pose_saturates_at_the_detector_edge_and_nan_is_no_fix(
    emulator: Emulator, driver: NorthStarDriver
) -> None:
    emulator.set_measure(lambda: NorthStarMeasurement(0.7, 6.0, 8.0, 2, (900, 900), 3, True))
    pose = fresh_pose(driver)
    r_edge = (1.0 - 0.05) / p.ceiling_k(2.8)  # spot half-separation 0.05
    assert pose.ok and math.hypot(pose.x_m, pose.y_m) == pytest.approx(r_edge, abs=POS_TOL)
    assert math.atan2(pose.y_m, pose.x_m) == pytest.approx(math.atan2(8.0, 6.0), abs=ANG_TOL)
    assert pose.theta_rad == pytest.approx(0.7, abs=ANG_TOL)
    emulator.set_measure(
        lambda: NorthStarMeasurement(0.7, float("nan"), 0.0, 2, (900, 900), 3, True)
    )
    assert not fresh_pose(driver).ok


def test_emulator_refuses_more_spots_than_it_can_track(emulator: Emulator) -> None:
    with serial.Serial(emulator.device_path, 115200, timeout=0.05) as ser:
        dec = p.FrameDecoder()

        def status_of(body: bytes) -> int:
            ser.reset_input_buffer()
            ser.write(p.encode_frame(body))
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:
                for frame in dec.feed(ser.read(256)):
                    st = p.find_tag(p.decode_tlvs(frame), p.STATUS)
                    if st is not None:
                        return p.decode_status(st)
            raise AssertionError("no STATUS")

        assert status_of(p.set_spots_body(list(range(1000, 1011)))) == 1
        assert status_of(p.set_spots_body([3025, 3925])) == 0
    assert p.decode_spot_ids(emulator.params[p.SPOT_ID]) == (3025, 3925)


def test_probe_keys_and_values(emulator: Emulator) -> None:
    out = probe_northstar(emulator.device_path, room=3, ceiling_m=2.8, timeout_s=3.0)
    assert set(out) == {
        "x_m",
        "y_m",
        "theta_rad",
        "spots_visible",
        "magnitudes",
        "room",
        "hardware",
        "software",
    }
    m = DEFAULT_MEASUREMENT
    assert out["x_m"] == pytest.approx(m.x, abs=POS_TOL)
    assert out["y_m"] == pytest.approx(m.y, abs=POS_TOL)
    assert out["theta_rad"] == pytest.approx(m.theta, abs=ANG_TOL)
    assert out["spots_visible"] == 2 and out["magnitudes"] == [3000, 2900] and out["room"] == 3
    assert (out["hardware"], out["software"]) == (HARDWARE, SOFTWARE)


def test_silent_pty_raises_in_about_the_timeout() -> None:
    master, slave = os.openpty()
    path = os.ttyname(slave)
    try:
        t0 = time.monotonic()
        with pytest.raises(NorthStarError) as e:
            probe_northstar(path, timeout_s=3.0)
        elapsed = time.monotonic() - t0
    finally:
        os.close(master)
        os.close(slave)
    assert 2.8 <= elapsed <= 4.0
    msg = str(e.value)
    assert path in msg and "HW_VERSION" in msg and "115200, 57600, 19200" in msg


def test_missing_port_raises_naming_it() -> None:
    with pytest.raises(NorthStarError, match="/dev/does-not-exist"):
        probe_northstar("/dev/does-not-exist", timeout_s=1.0)


def test_status_failures_are_retried_up_to_four_times(emulator: Emulator) -> None:
    emulator.fail_next_status(3)
    with NorthStarDriver(emulator.device_path, timeout_s=1.5) as drv:
        assert fresh_pose(drv).ok
    disables = [r for r in emulator.requests() if r[0].children == (p.Tlv(p.REPORT_AUTO),)]
    assert len(disables) == 4
    emulator.fail_next_status(4)
    with pytest.raises(NorthStarError, match="4 times"):
        NorthStarDriver(emulator.device_path, timeout_s=1.5).start()


def test_silent_device_triggers_reconnect_with_backoff(emulator: Emulator) -> None:
    drv = NorthStarDriver(emulator.device_path, timeout_s=0.6, silence_s=0.5)
    drv.start()
    try:
        fresh_pose(drv)
        emulator.set_silent(True)
        deadline = time.monotonic() + 5.0
        while drv.stats.failed_starts < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert drv.stats.failed_starts >= 2  # kept retrying while the device was silent
        emulator.set_silent(False)
        deadline = time.monotonic() + 5.0
        while drv.stats.reconnects < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert drv.stats.reconnects == 1
        assert fresh_pose(drv).ok
    finally:
        drv.close()


def test_vanished_device_does_not_kill_the_driver_and_close_joins(emulator: Emulator) -> None:
    drv = NorthStarDriver(emulator.device_path, timeout_s=0.6, silence_s=0.5)
    drv.start()
    fresh_pose(drv)
    emulator.close()
    deadline = time.monotonic() + 3.0
    while drv.stats.failed_starts < 1 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert drv.stats.failed_starts >= 1  # noticed the loss and is trying to reconnect
    t0 = time.monotonic()
    drv.close()
    assert time.monotonic() - t0 < 3.0
    assert drv.stats.reconnects == 0
