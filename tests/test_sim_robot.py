"""The simulated Robotino: motion limits, contact, and each sensor's model and statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.omnidrive import layout
from drivers.sim import odometry
from drivers.sim.laser import (
    ANGLES,
    CODE_NO_ECHO,
    CODE_TOO_FAR,
    STEP_FIRST,
    STEP_FRONT,
    TIME_INCREMENT,
    push_broom_mount,
    range_sigma,
)
from drivers.sim.robot import CHASSIS_RADIUS_M, IR_MAX_M, SimRobot, ir_sigma
from drivers.sim.world import load_world, world_from_json

UP = STEP_FRONT - STEP_FIRST  # beam index pointing up (push-broom)
LEFT = UP + 256  # +90 deg: the robot's left
RIGHT = UP - 256


def empty_world(solids: list | None = None):
    return world_from_json({"name": "empty", "ceiling_z": 3.0, "solids": solids or []})


def drive(robot: SimRobot, v: tuple[float, float, float], seconds: float) -> None:
    for _ in range(round(seconds / 0.1)):
        robot.set_velocity(*v)
        robot.step(0.1)


def test_speed_acceleration_and_timeout_limits() -> None:
    r = SimRobot(empty_world(), seed=1, noise_free=True)
    drive(r, (2.0, 0.0, 10.0), 0.5)
    assert r.v[0] == pytest.approx(0.2, abs=1e-9)  # 0.4 m/s^2 from rest
    drive(r, (2.0, 0.0, 10.0), 4.0)
    assert math.hypot(r.v[0], r.v[1]) == pytest.approx(0.8) and r.v[2] == pytest.approx(math.pi)
    r.step(3.0)  # no command: after 0.5 s the controller stops the robot (0.8 / 0.4 s)
    assert np.allclose(r.v, 0.0)


def test_bumper_and_no_penetration() -> None:
    w = load_world("fiee_corridor")
    r = SimRobot(w, seed=1, noise_free=True, start=(-0.6, 0.0, math.pi))
    assert not r.bumper()
    drive(r, (0.3, 0.0, 0.0), 6.0)
    assert r.bumper()
    assert r.x >= -1.5 + CHASSIS_RADIUS_M - 1e-9
    assert r.x == pytest.approx(-1.5 + CHASSIS_RADIUS_M, abs=0.01)


def test_ir_reads_the_wall_ahead_and_clips_the_rest() -> None:
    w = load_world("fiee_corridor")
    x = -1.5 + CHASSIS_RADIUS_M + 0.15
    r = SimRobot(w, seed=1, noise_free=True, start=(x, 0.0, math.pi))
    d = r.distances()
    assert d[0] == pytest.approx(0.15)
    # Sensors 2 and 9 (+-40 deg) see the wall along the slant from the chassis edge.
    slant = (0.15 + CHASSIS_RADIUS_M) / math.cos(math.radians(40)) - CHASSIS_RADIUS_M
    assert d[1] == pytest.approx(slant) and d[8] == pytest.approx(slant)
    assert d[2:8] == [IR_MAX_M] * 6


def test_ir_noise_statistics() -> None:
    w = load_world("fiee_corridor")
    r = SimRobot(w, seed=4, start=(-1.5 + CHASSIS_RADIUS_M + 0.15, 0.0, math.pi))
    d = np.array([r.distances()[0] for _ in range(2000)])
    assert d.mean() == pytest.approx(0.15, abs=0.001)
    assert d.std() == pytest.approx(float(ir_sigma(0.15)), rel=0.1)


def test_odometry_is_exact_without_noise_and_curves_with_radius_mismatch(monkeypatch) -> None:
    r = SimRobot(empty_world(), seed=1, noise_free=True)
    drive(r, (0.4, 0.1, 0.3), 10.0)
    x, y, rot, *_ = r.odometry()
    assert (x, y, rot) == pytest.approx(r.true_pose(), abs=1e-9)

    monkeypatch.setattr(odometry, "SLIP_SD", 0.0)
    monkeypatch.setattr(odometry, "RADIUS_JITTER", 0.0)
    r = SimRobot(empty_world(), seed=1)
    drive(r, (0.4, 0.0, 0.0), 10.0)
    assert r.true_pose()[2] == 0.0 and r.true_pose()[1] == 0.0  # truly straight
    e = odometry.E_SYSTEMATIC
    rb = layout("robotino2").rb
    expected = math.sqrt(3) / 2 * (e[0] - e[2]) / (3 * rb) * r.x  # rad per metre * distance
    assert r.odometry()[2] == pytest.approx(expected, rel=0.05)


def test_encoder_quantization() -> None:
    r = SimRobot(empty_world(), seed=2)
    lay = r.layout
    per_rad = odometry.EDGES_PER_REV * lay.gear / (2 * math.pi)
    for _ in range(30):
        r.set_velocity(0.3, 0.05, 0.2)
        r.step(0.01)
        v = np.array(r.odometry()[3:6])
        edges = lay.body_to_wheels(v) * 0.01 * per_rad
        np.testing.assert_allclose(edges, np.round(edges), atol=1e-6)


def test_laser_geometry_and_per_beam_timing() -> None:
    w = load_world("fiee_corridor")
    r = SimRobot(w, seed=1, noise_free=True, start=(1.0, 0.0, 0.0))
    r.step(0.2)
    s = r.scan()
    assert s.ranges_mm.shape == (682,)
    assert s.ranges_mm[UP] == 2600  # ceiling 3.0 m, laser 0.40 m up
    assert s.ranges_mm[LEFT] == 1200 and s.ranges_mm[RIGHT] == 1200
    assert s.ranges_mm[0] == round(0.40 / -math.cos(ANGLES[0]) * 1000)  # the floor
    np.testing.assert_allclose(np.diff(s.beam_times), TIME_INCREMENT)
    assert s.beam_times[0] == pytest.approx(r.t - 0.1 + 44 * TIME_INCREMENT)
    drive(r, (0.4, 0.0, 0.0), 2.0)
    s = r.scan()
    shift = s.origins[-1] - s.origins[0]
    assert shift[0] == pytest.approx(0.4 * 681 * TIME_INCREMENT, rel=1e-6)


def test_laser_noise_statistics_and_error_codes() -> None:
    w = load_world("fiee_corridor")
    r = SimRobot(w, seed=3, start=(1.0, 0.0, 0.0))
    r.step(0.2)
    scans = np.array([r.scan().ranges_mm for _ in range(1500)], dtype=float) / 1000
    floor = 0.40 / -math.cos(ANGLES[0])  # 0.81 m
    for beam, true in ((UP, 2.60), (0, floor)):
        assert scans[:, beam].mean() == pytest.approx(true, abs=0.002)
        assert scans[:, beam].std() == pytest.approx(float(range_sigma(true)), rel=0.1)
    # The datasheet's accuracy is the 2-sigma band: +-10 mm to 1 m, +-1 % beyond.
    assert np.mean(np.abs(scans[:, 0] - floor) <= 0.010) == pytest.approx(0.954, abs=0.02)
    assert np.mean(np.abs(scans[:, UP] - 2.60) <= 0.026) == pytest.approx(0.954, abs=0.02)

    far = empty_world([{"kind": "wall", "center": [0.0, 6.5, 1.0], "size": [30, 0.2, 2]}])
    r = SimRobot(far, seed=1, start=(0.0, 0.0, 0.0))
    codes = r.scan().ranges_mm
    assert codes[LEFT] == CODE_TOO_FAR  # wall 6.4 m away, beyond 5.6 m
    nothing = world_from_json({"name": "n", "ceiling_z": 50.0, "solids": []})
    r = SimRobot(nothing, seed=1, start=(0.0, 0.0, 0.0))
    assert r.scan().ranges_mm[UP] == CODE_TOO_FAR  # ceiling 49.5 m up
    assert r.scan().ranges_mm[LEFT] == CODE_NO_ECHO  # horizontal: nothing at all


def test_same_seed_same_readings_different_seed_different() -> None:
    w = load_world("fiee_corridor")

    def record(seed: int) -> list:
        r = SimRobot(w, seed=seed)
        out = []
        for _ in range(20):
            r.set_velocity(0.3, 0.0, 0.1)
            r.step(0.05)
            out += [r.odometry(), tuple(r.distances()), r.northstar(), tuple(r.laser_scan()[0])]
        return out

    assert record(5) == record(5)
    assert record(5) != record(6)


def test_power_management() -> None:
    r = SimRobot(load_world("fiee_corridor"), seed=1)
    p = r.power()
    assert set(p) >= {"voltage", "current", "batteryLow"}
    assert 22.0 < p["voltage"] < 26.0 and p["current"] > 0 and p["batteryLow"] is False


def test_default_mount_is_the_pipelines_default() -> None:
    from server.core.params import LaserMount

    np.testing.assert_allclose(push_broom_mount(), LaserMount().matrix(), atol=1e-12)
