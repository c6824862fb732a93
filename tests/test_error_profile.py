"""Error profiles of the simulated robot: the documented ranges hold over many seeds, each
source does what drivers/sim/error_profile.py says, and ``seed`` adds nothing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.angles import wrap_angle
from drivers.sim.error_profile import (
    ErrorProfile,
    ProfileError,
    draw_profile,
)
from drivers.sim.laser import push_broom_mount
from drivers.sim.robot import SimRobot
from drivers.sim.world import World

SEEDS = range(300)


def _empty_world() -> World:
    return World(name="empty", floor_z=0.0, ceiling_z=3.0, solids=[], start=(0.0, 0.0, 0.0))


def test_seed_profile_adds_nothing() -> None:
    p = draw_profile("seed", 7)
    assert p == ErrorProfile()
    assert p.odometry_scale is None and not p.slips and p.floor is None
    robot = SimRobot(_empty_world(), seed=7)
    assert robot.odometry_model.body_scale is None
    np.testing.assert_array_equal(robot.laser.mount, push_broom_mount())
    with pytest.raises(ProfileError, match="realistic"):
        draw_profile("optimistic", 1)


def test_realistic_statistics_over_seeds() -> None:
    profiles = [draw_profile("realistic", s) for s in SEEDS]
    fwd = np.array([p.forward_scale for p in profiles])
    lat = np.array([p.lateral_scale for p in profiles])
    rot = np.array([p.rotation_scale for p in profiles])
    for k, (lo, hi) in ((fwd, (0.01, 0.03)), (lat, (0.01, 0.03)), (rot, (0.02, 0.05))):
        assert lo <= np.abs(k).min() and np.abs(k).max() <= hi
        # uniform magnitudes: mean at the middle of the range, both ends reached
        assert abs(np.abs(k).mean() - (lo + hi) / 2) < 0.07 * (hi - lo)  # ~4 s.d. of the mean
        assert np.abs(k).min() < lo + 0.1 * (hi - lo) and np.abs(k).max() > hi - 0.1 * (hi - lo)
        # random sign
        assert 0.4 < np.mean(k > 0) < 0.6
    turn = np.array([p.turn_slip_s for p in profiles])
    assert turn.min() >= 0.02 and turn.max() <= 0.06
    spin = np.array([p.spin_drift_m_per_rad for p in profiles])
    assert spin.min() >= 0.0 and spin.max() <= 0.01 and spin.mean() > 0.004
    rpy = np.degrees(np.array([p.mount_rpy for p in profiles]))
    assert np.abs(rpy).max() <= 2.0 and np.abs(rpy).max(axis=0).min() > 1.9
    assert np.all(np.abs(rpy.mean(axis=0)) < 0.25)
    off = np.array([p.mount_offset for p in profiles])
    assert np.abs(off).max() <= 0.01 and np.abs(off).max(axis=0).min() > 0.0095
    tilt = np.degrees([p.floor.max_tilt_rad for p in profiles])
    assert tilt.min() >= 0.25 - 1e-9 and tilt.max() <= 0.5 + 1e-9
    # different robots differ; the same seed is the same robot
    assert len({p.forward_scale for p in profiles}) == len(profiles)
    assert draw_profile("realistic", 11) == draw_profile("realistic", 11)


def test_floor_tilts_at_most_half_a_degree_over_a_few_metres() -> None:
    rng = np.random.default_rng(0)
    for seed in (1, 2, 3, 4, 5):
        floor = draw_profile("realistic", seed).floor
        x, y = rng.uniform(-50, 50, 20000), rng.uniform(-50, 50, 20000)
        th = rng.uniform(-math.pi, math.pi, 20000)
        roll, pitch, h = floor.attitude(x, y, th)
        tilt = np.degrees(np.hypot(roll, pitch))
        assert tilt.max() <= math.degrees(floor.max_tilt_rad) + 1e-9 <= 0.5 + 1e-9
        assert tilt.max() > 0.5 * math.degrees(floor.max_tilt_rad)  # the bound is nearly met
        assert np.abs(h).max() < 0.006  # a few millimetres of height
        # wavelengths of 2-6 m: the tilt changes within a few metres, not within centimetres
        wl = 2 * math.pi / np.linalg.norm(np.asarray(floor.wavevectors), axis=1)
        assert np.all((wl >= 2.0) & (wl <= 6.0))


def _drive(robot: SimRobot, v: tuple[float, float, float], seconds: float) -> None:
    robot.set_velocity(*v)
    for _ in range(round(seconds / 0.1)):
        robot.set_velocity(*v)
        robot.step(0.1)
    robot.set_velocity(0.0, 0.0, 0.0)
    for _ in range(30):
        robot.set_velocity(0.0, 0.0, 0.0)
        robot.step(0.1)


@pytest.mark.parametrize("seed", [3, 4])
def test_odometry_reports_the_drawn_scales(seed: int) -> None:
    """Noise-free sensors on a realistic robot: odometry / truth = 1 + k per axis."""
    p = draw_profile("realistic", seed)
    exact = ErrorProfile(
        name="realistic",
        forward_scale=p.forward_scale,
        lateral_scale=p.lateral_scale,
        rotation_scale=p.rotation_scale,
    )
    for v, k, axis in (
        ((0.4, 0.0, 0.0), p.forward_scale, 0),
        ((0.0, 0.3, 0.0), p.lateral_scale, 1),
        ((0.0, 0.0, 0.8), p.rotation_scale, 2),
    ):
        robot = SimRobot(_empty_world(), seed=seed, noise_free=True, profile=exact)
        _drive(robot, v, 5.0)
        odo = robot.odometry()
        if axis == 2:
            # one turn and a bit, unwrapped: theta is wrapped, so compare the increments
            true_turn = robot._unwrapped
            odo_turn = true_turn * (1.0 + k)
            assert abs(wrap_angle(odo[2] - odo_turn)) < 2e-3
        else:
            true_d = math.hypot(robot.x, robot.y)
            assert true_d > 1.0
            assert math.hypot(odo[0], odo[1]) / true_d == pytest.approx(1.0 + k, abs=5e-4)


def test_slip_moves_the_robot_but_not_its_odometry() -> None:
    p = draw_profile("realistic", 5)
    robot = SimRobot(_empty_world(), seed=5, noise_free=True, profile=p)
    _drive(robot, (0.0, 0.0, 1.0), 6.0)  # on the spot
    turned = abs(robot._unwrapped)
    # the robot turns about a point c_spin off its centre: the centre moves along a chord
    drift = math.hypot(robot.x, robot.y)
    assert drift == pytest.approx(2 * p.spin_drift_m_per_rad * abs(math.sin(turned / 2)), rel=0.01)
    assert drift > 0.001
    odo = robot.odometry()
    assert math.hypot(odo[0], odo[1]) < 1e-9
    # turned back as far, the centre does not come back: the drift is along the same
    # robot-fixed direction whichever way the robot turns, c_spin |omega| R(theta) u, so
    # the way back over the same headings adds the same chord again
    chord = np.array([robot.x, robot.y])
    _drive(robot, (0.0, 0.0, -1.0), 6.0)
    assert abs(robot._unwrapped) < 0.01 * turned
    assert np.allclose([robot.x, robot.y], 2 * chord, rtol=0.03, atol=2e-5)
    # while driving and turning, the body skids outward of the turn: to the right for a left turn
    slip_only = ErrorProfile(name="realistic", turn_slip_s=0.05)
    robot = SimRobot(_empty_world(), seed=5, noise_free=True, profile=slip_only)
    _drive(robot, (0.4, 0.0, 0.3), 5.0)
    odo = robot.odometry()
    assert math.hypot(robot.x - odo[0], robot.y - odo[1]) > 0.005
    # lateral in the robot's frame at the end: the truth lies right of the odometry's track
    c, s = math.cos(robot.theta), math.sin(robot.theta)
    left = -(robot.x - odo[0]) * s + (robot.y - odo[1]) * c
    assert left < 0


def test_laser_sits_on_the_misaligned_mount() -> None:
    p = draw_profile("realistic", 9)
    robot = SimRobot(_empty_world(), seed=9, profile=p)
    np.testing.assert_allclose(robot.laser.mount, p.mount_delta() @ push_broom_mount())
    r, pi, _ = p.mount_rpy
    # the beam straight up (laser x) leans by the mount's roll and pitch
    up = robot.laser.mount[:3, :3] @ np.array([1.0, 0.0, 0.0])
    assert math.degrees(math.acos(up[2])) == pytest.approx(
        math.degrees(math.acos(math.cos(r) * math.cos(pi))), abs=1e-6
    )
    offset = robot.laser.mount[:3, 3] - push_broom_mount()[:3, 3]
    assert np.abs(offset).max() <= 0.01 + 1e-12


def test_tilted_robot_casts_its_beams_tilted() -> None:
    """On an uneven floor the same beams meet the flat ceiling and floor elsewhere, by about
    range x tilt."""
    p = draw_profile("realistic", 2)
    flat = SimRobot(_empty_world(), seed=2, noise_free=True)
    only_floor = ErrorProfile(name="realistic", floor=p.floor)
    tilted = SimRobot(_empty_world(), seed=2, noise_free=True, profile=only_floor)
    for r in (flat, tilted):
        r.step(0.2)
    a, b = flat.scan(), tilted.scan()
    near = (a.true_range_m < 3.0) & (b.true_range_m < 3.0)
    shift = np.linalg.norm(a.hit_points[near] - b.hit_points[near], axis=1)
    roll, pitch, _ = p.floor.attitude(np.zeros(1), np.zeros(1), np.zeros(1))
    tilt = float(np.hypot(roll, pitch)[0])
    assert tilt > 0
    assert 0.0002 < np.median(shift) < 3.0 * 3.0 * math.tan(tilt) + 0.006
