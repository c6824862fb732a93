"""The Robotino REST emulator over real HTTP on 127.0.0.1, and its kinematic robot."""

from __future__ import annotations

import io
import json
import math
import threading
import time

import numpy as np
import pytest
import requests

from drivers.omnidrive import PRESETS
from drivers.sim.kinematic_robot import (
    IR_MAX_M,
    LASER_STEP,
    KinematicRobot,
    ray_to_square,
)
from drivers.sim.rest_emulator import CAM0_JPEG, RestEmulator

SID = {"sid": "pytest"}


class FakeClock:
    """A settable clock [s] for deterministic integration tests."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class FixedRobot:
    """A backend with fixed, distinctive readings (numpy types on purpose)."""

    def __init__(self) -> None:
        self.calls: list[tuple[float, float, float, float]] = []
        self.lock = threading.Lock()
        self.scan: dict | None = {
            "seq": 7,
            "stamp": 12.5,
            "angle_min": -1.0,
            "angle_max": 1.0,
            "angle_increment": 0.5,
            "time_increment": 0.001,
            "scan_time": 0.1,
            "range_min": 0.02,
            "range_max": 5.6,
            "ranges": np.array([1.0, 0.0, np.nan, 2.5, np.inf]),
            "intensities": [],
        }

    def set_velocity(self, vx: float, vy: float, omega: float) -> None:
        with self.lock:
            self.calls.append((time.monotonic(), vx, vy, omega))

    def odometry(self):
        return (np.float64(1.25), -0.5, np.float32(0.75), 0.1, -0.2, 0.3, np.int64(42))

    def distances(self):
        return tuple(np.linspace(0.04, 0.30, 9))

    def bumper(self) -> bool:
        return np.bool_(True)

    def power(self) -> dict:
        return {"voltage": 23.5, "current": 1.5, "batteryLow": False}

    def scan0(self):
        return self.scan


@pytest.fixture
def fixed():
    robot = FixedRobot()
    with RestEmulator(robot) as emu:
        yield emu, robot


def get(emu: RestEmulator, path: str, **kw) -> requests.Response:
    return requests.get(emu.url + path, params=SID, timeout=2, **kw)


# ---------------------------------------------------------------------- endpoint shapes
def test_odometry_shape_and_values(fixed):
    emu, _ = fixed
    r = get(emu, "/data/odometry")
    assert r.status_code == 200 and r.headers["Content-Type"] == "application/json"
    d = r.json()
    assert d == [1.25, -0.5, 0.75, 0.1, -0.2, 0.3, 42]
    assert isinstance(d[6], int)


def test_distances_in_metres_and_other_units():
    robot = FixedRobot()
    expect_m = list(np.linspace(0.04, 0.30, 9))
    for unit, k in (("m", 1.0), ("cm", 100.0), ("mm", 1000.0)):
        with RestEmulator(robot, ir_unit=unit) as emu:
            d = get(emu, "/data/distancesensorarray").json()
        assert len(d) == 9
        assert d == pytest.approx([v * k for v in expect_m])


def test_bumper_power_io(fixed):
    emu, _ = fixed
    assert get(emu, "/data/bumper").json() == {"value": True}
    assert get(emu, "/data/powermanagement").json() == {
        "voltage": 23.5,
        "current": 1.5,
        "batteryLow": False,
    }
    di = get(emu, "/data/digitalinputarray").json()
    ai = get(emu, "/data/analoginputarray").json()
    relays = get(emu, "/data/relaystatus").json()
    assert di == [False] * 8 and ai == [0.0] * 8 and relays == [False, False]


def test_scan0_zero_means_no_return(fixed):
    emu, robot = fixed
    d = get(emu, "/data/scan0").json()
    assert set(d) == {
        "seq",
        "stamp",
        "angle_min",
        "angle_max",
        "angle_increment",
        "time_increment",
        "scan_time",
        "range_min",
        "range_max",
        "ranges",
        "intensities",
    }
    assert d["seq"] == 7 and d["stamp"] == 12.5
    assert d["ranges"] == [1.0, 0.0, 0.0, 2.5, 0.0]  # NaN and inf become "no return"
    robot.scan = None
    r = get(emu, "/data/scan0")
    assert r.status_code == 404 and "laser" in r.json()["error"]


def test_cam0_is_a_jpeg(fixed):
    emu, _ = fixed
    r = get(emu, "/cam0")
    assert r.status_code == 200 and r.headers["Content-Type"] == "image/jpeg"
    assert r.content == CAM0_JPEG
    assert r.content[:2] == b"\xff\xd8" and r.content[-2:] == b"\xff\xd9"
    image = pytest.importorskip("PIL.Image")
    im = image.open(io.BytesIO(r.content))
    im.load()
    assert im.format == "JPEG" and im.size == (32, 24)


def test_any_sid_or_none_is_accepted(fixed):
    emu, _ = fixed
    for params in ({}, {"sid": "x"}, {"sid": ""}, {"sid": "a b", "other": "1"}):
        r = requests.get(emu.url + "/data/bumper", params=params, timeout=2)
        assert r.status_code == 200 and r.json() == {"value": True}


# ---------------------------------------------------------------------- omnidrive
def test_put_and_post_omnidrive_reach_backend(fixed):
    emu, robot = fixed
    t0 = time.monotonic()
    r = requests.put(emu.url + "/data/omnidrive", params=SID, json=[0.1, -0.2, 0.3], timeout=2)
    assert r.status_code == 200
    r = requests.post(emu.url + "/data/omnidrive", params=SID, json=[0.4, 0, -1], timeout=2)
    assert r.status_code == 200
    got = emu.received_commands()
    assert [(c.vx, c.vy, c.omega, c.method) for c in got] == [
        (0.1, -0.2, 0.3, "PUT"),
        (0.4, 0.0, -1.0, "POST"),
    ]
    assert t0 <= got[0].t <= got[1].t <= time.monotonic()
    assert [c[1:] for c in robot.calls[:2]] == [(0.1, -0.2, 0.3), (0.4, 0.0, -1.0)]


@pytest.mark.parametrize(
    "body",
    [
        b"",
        b"not json",
        b"[1, 2]",
        b"[1, 2, 3, 4]",
        b'{"vx": 1}',
        b'[1, "2", 3]',
        b"[true, 0, 0]",
        b"[NaN, 0, 0]",
        b"[1e999, 0, 0]",
        b"\xff\xfe",
    ],
)
def test_malformed_omnidrive_is_400(fixed, body):
    emu, robot = fixed
    r = requests.put(emu.url + "/data/omnidrive", params=SID, data=body, timeout=2)
    assert r.status_code == 400
    assert "error" in r.json()
    assert emu.received_commands() == [] and robot.calls == []


def test_unknown_path_404_wrong_method_405(fixed):
    emu, _ = fixed
    r = get(emu, "/data/nothing")
    assert r.status_code == 404 and "/data/nothing" in r.json()["error"]
    r = requests.put(emu.url + "/data/odometry", json=[1], timeout=2)
    assert r.status_code == 405 and "error" in r.json()
    r = requests.get(emu.url + "/data/omnidrive", timeout=2)
    assert r.status_code == 405


def test_backend_failure_is_500_and_server_survives():
    class Broken(FixedRobot):
        def odometry(self):
            raise RuntimeError("encoder gone")

    with RestEmulator(Broken()) as emu:
        r = get(emu, "/data/odometry")
        assert r.status_code == 500 and "encoder gone" in r.json()["error"]
        assert get(emu, "/data/bumper").json() == {"value": True}


def test_keepalive_connection_is_reused(fixed):
    emu, _ = fixed
    with requests.Session() as s:
        for _ in range(5):
            assert s.get(emu.url + "/data/bumper", timeout=2).status_code == 200
        r = s.get(emu.url + "/data/bumper", timeout=2)
        assert r.raw.version == 11 and r.headers.get("Connection", "").lower() != "close"


# ---------------------------------------------------------------------- watchdog
def test_watchdog_stops_robot_200ms_after_last_command(fixed):
    emu, robot = fixed
    with requests.Session() as s:
        for _ in range(8):  # well under 200 ms apart: the watchdog must not fire in between
            s.put(emu.url + "/data/omnidrive", json=[0.3, 0, 0], timeout=2)
            time.sleep(0.05)
        arrivals = [c.t for c in emu.received_commands()]
        before = emu.watchdog_stops
        if max(np.diff(arrivals)) < 0.19:  # (a badly loaded host may space them wider)
            assert before == 0
            assert all(c[1:] == (0.3, 0.0, 0.0) for c in robot.calls)
        last = arrivals[-1]
        time.sleep(0.45)
    stops = [c for c in robot.calls if c[1:] == (0.0, 0.0, 0.0)]
    assert emu.watchdog_stops == before + 1
    assert 0.2 <= stops[-1][0] - last <= 0.26


def test_watchdog_idle_without_commands(fixed):
    emu, robot = fixed
    time.sleep(0.3)
    assert robot.calls == [] and emu.watchdog_stops == 0


# ---------------------------------------------------------------------- lifetime
def test_close_frees_port_and_joins_threads():
    def emulator_threads() -> set[threading.Thread]:
        return {t for t in threading.enumerate() if t.name.startswith("rest-emulator")}

    before = emulator_threads()
    robot = FixedRobot()
    emu = RestEmulator(robot).start()
    assert len(emulator_threads() - before) == 2  # the server and the watchdog
    url = emu.url
    s = requests.Session()
    assert s.get(url + "/data/bumper", timeout=2).ok  # an open keep-alive connection
    t0 = time.monotonic()
    emu.close()
    assert time.monotonic() - t0 < 1.0
    assert not emulator_threads() - before
    with pytest.raises(requests.ConnectionError):
        s.get(url + "/data/bumper", timeout=1)
    emu.start()  # same port again
    assert emu.url == url and s.get(url + "/data/bumper", timeout=2).ok
    emu.close()
    emu.close()  # idempotent
    s.close()


# ---------------------------------------------------------------------- kinematic robot
def test_kinematic_robot_acceleration_and_speed_limit():
    clock = FakeClock()
    robot = KinematicRobot(clock=clock)
    robot.set_velocity(2.0, 0.0, 0.0)  # over the 0.8 m/s limit
    clock.t += 1.0
    x, _, _, vx, vy, om, _ = robot.odometry()
    assert (vy, om) == (0.0, 0.0)
    assert vx == pytest.approx(0.4) and x == pytest.approx(0.2)  # a = 0.4 m/s^2
    clock.t += 1.5
    x, *_, seq = robot.odometry()
    vx = robot.odometry()[3]
    assert vx == pytest.approx(0.8)  # clamped
    # ramp to 0.8 takes 2 s (0.8 m), then 0.5 s at 0.8 m/s
    assert x == pytest.approx(0.8 + 0.4)
    assert seq == 250  # 10 ms controller cycles
    robot.set_velocity(0.0, 0.0, 0.0)
    clock.t += 1.0
    assert robot.odometry()[3] == pytest.approx(0.4)
    clock.t += 5.0
    o = robot.odometry()
    assert o[3:6] == (0.0, 0.0, 0.0)
    assert o[0] == pytest.approx(1.2 + 0.8)  # decelerating 0.8 -> 0 covers 0.8 m


def test_kinematic_robot_rotation_limits_and_circle():
    clock = FakeClock()
    robot = KinematicRobot(clock=clock, layout=PRESETS["robotino3"])
    alpha = 0.4 / 0.175  # rim acceleration of a pure rotation [rad/s^2]
    robot.set_velocity(0.0, 0.0, 10.0)  # over 180 deg/s
    clock.t += 0.5
    assert robot.odometry()[5] == pytest.approx(0.5 * alpha)
    clock.t += 5.0
    assert robot.odometry()[5] == pytest.approx(math.pi)
    # a circle: v = 0.2 m/s, omega = 0.5 rad/s -> radius 0.4 m about (0, 0.4) in the
    # frame of the start of the steady arc
    robot = KinematicRobot(clock=clock)
    robot.set_velocity(0.2, 0.0, 0.5)
    clock.t += 10.0
    x0, y0, p0, vx, vy, om, _ = robot.odometry()
    assert (vx, vy, om) == pytest.approx((0.2, 0.0, 0.5))
    clock.t += math.pi / 0.5  # half a turn
    x1, y1, p1, *_ = robot.odometry()
    centre = np.array([x0 - 0.4 * math.sin(p0), y0 + 0.4 * math.cos(p0)])
    assert np.hypot(x1 - centre[0], y1 - centre[1]) == pytest.approx(0.4, abs=1e-4)
    assert math.hypot(x1 - x0, y1 - y0) == pytest.approx(0.8, abs=1e-4)
    assert abs(math.remainder(p1 - p0 - math.pi, 2 * math.pi)) < 1e-9
    assert -math.pi < p1 <= math.pi


def test_kinematic_robot_ir_sees_the_wall_ahead():
    clock = FakeClock()
    robot = KinematicRobot(clock=clock, room_half_m=1.5, ir_radius_m=0.2)
    assert robot.distances() == (IR_MAX_M,) * 9  # centre of a 3 m room: nothing in range
    robot.set_velocity(0.4, 0.0, 0.0)
    clock.t += 1.0  # ramp: 0.2 m
    clock.t += 2.5  # + 1.0 m at 0.4 m/s
    robot.set_velocity(0.0, 0.0, 0.0)
    clock.t += 1.0  # decelerate: + 0.2 m -> x = 1.4
    x = robot.odometry()[0]
    assert x == pytest.approx(1.4)
    d = robot.distances()
    assert d[0] == pytest.approx(0.04)  # sensor 1 at x = 1.6 is in the wall: minimum
    robot2 = KinematicRobot(clock=clock, room_half_m=1.5, ir_radius_m=0.2)
    robot2.set_velocity(0.4, 0.0, 0.0)
    clock.t += 1.0 + 2.0
    robot2.set_velocity(0.0, 0.0, 0.0)
    clock.t += 1.0  # x = 0.2 + 0.8 + 0.2 = 1.2
    d = robot2.distances()
    assert d[0] == pytest.approx(1.5 - 1.2 - 0.2)
    # sensors 2 and 9 at +-40 deg: the sensor at (1.2 + 0.2 cos40, 0.2 sin40) to x = 1.5
    c40 = math.cos(math.radians(40))
    assert d[1] == pytest.approx((1.5 - 1.2 - 0.2 * c40) / c40)
    assert d[8] == pytest.approx(d[1])
    assert d[2:8] == (IR_MAX_M,) * 6  # facing away from the wall


def test_kinematic_robot_scan0_square_room():
    robot = KinematicRobot(room_half_m=1.5)
    s = robot.scan0()
    r = np.array(s["ranges"])
    assert len(r) == 682 and s["angle_increment"] == LASER_STEP
    assert s["angle_min"] == pytest.approx(-340 * LASER_STEP)
    assert s["angle_max"] == pytest.approx(341 * LASER_STEP)
    front = 384 - 44
    assert r[front] == pytest.approx(1.5)  # straight ahead to x = 1.5
    left = front + 256  # +90 deg
    assert r[left] == pytest.approx(1.5)
    diag = front + 128  # +45 deg, to the corner
    assert r[diag] == pytest.approx(1.5 * math.sqrt(2))


def test_ray_to_square_from_outside_and_misses():
    d = ray_to_square(3.0, 0.0, np.array([math.pi, 0.0, math.pi / 2]), 1.0)
    assert d[0] == pytest.approx(2.0) and np.isinf(d[1]) and np.isinf(d[2])


def test_kinematic_robot_logs_its_commands():
    clock = FakeClock()
    robot = KinematicRobot(clock=clock)
    robot.set_velocity(0.1, 0.2, 0.3)
    clock.t += 0.5
    robot.set_velocity(0, 0, 0)
    assert robot.commands() == [(100.0, 0.1, 0.2, 0.3), (100.5, 0.0, 0.0, 0.0)]
    assert json.dumps(robot.power()) and robot.bumper() is False
