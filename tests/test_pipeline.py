"""The deterministic pipeline end to end on synthetic streams."""

import math

import numpy as np
import pytest

from server.core.events import (
    BumperReading,
    DriveCommand,
    HeadingReading,
    IrReading,
    LaserScan,
    OdometryReading,
    ParamChange,
)
from server.core.navigation import NavState
from server.core.params import Params
from server.core.pipeline import Pipeline
from server.sim.synthetic import corridor_stream


def run(events, params=None):
    p = Pipeline(params)
    for ev in events:
        p.step(ev)
    p.flush()
    return p


def test_straight_corridor_map_has_walls_floor_and_ceiling_in_place():
    p = run(corridor_stream(10.0))
    assert p.counts.scans == 100
    pts = p.map.points()
    assert len(p.map) == pts.shape[0] > 100 * 400
    # every point lies on a wall (|y| = 1.2), the floor (z = 0) or the ceiling (z = 3)
    on_wall = np.isclose(np.abs(pts[:, 1]), 1.2, atol=6e-4)  # ranges kept to 1 mm
    on_ceiling = np.isclose(pts[:, 2], 3.0, atol=6e-4)
    assert np.all(on_wall | on_ceiling)
    assert pts[:, 0].min() == pytest.approx(0.0, abs=0.01)
    assert pts[:, 0].max() == pytest.approx(1.98, abs=0.01)  # the last scan, flushed
    np.testing.assert_allclose(p.pose, [1.98, 0.0, 0.0], atol=1e-9)


def test_same_events_give_bit_identical_trajectory_and_map():
    events = list(corridor_stream(5.0))
    events.insert(100, ParamChange(2.5, {"ekf": {"r_theta": 0.001}}))
    a, b = run(events), run(events)
    assert np.array_equal(a.trajectory.array, b.trajectory.array)
    assert np.array_equal(a.map.points(), b.map.points())
    assert np.array_equal(a.map.field("t"), b.map.field("t"))


def test_scan_waits_for_odometry_and_uses_per_beam_poses():
    p = Pipeline()
    angles = np.radians([90.0, 90.0])
    p.step(OdometryReading(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0))
    p.step(LaserScan(0.0, angles, np.array([1.0, 1.0]), 0.05, 0.1))
    assert len(p.map) == 0  # its last beam (t = 0.05) is not covered by odometry yet
    p.step(OdometryReading(0.1, 0.1, 0.0, 0.0, 1.0, 0.0, 0.0, 1))
    pts = p.map.points()
    np.testing.assert_allclose(pts[:, 0], [0.0, 0.05], atol=1e-6)  # de-skewed
    np.testing.assert_allclose(pts[:, 1], [1.0, 1.0], atol=1e-6)


def test_a_scan_is_projected_after_waiting_without_odometry():
    p = Pipeline()
    p.step(OdometryReading(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0))
    p.step(LaserScan(0.1, np.radians([90.0]), np.array([1.0]), 0.0, 0.1))
    p.step(IrReading(0.4, (0.3,) * 9))
    assert len(p.map) == 0
    p.step(IrReading(0.65, (0.3,) * 9))
    assert len(p.map) == 1


def test_odometry_origin_is_the_first_reading():
    p = Pipeline(Params.model_validate({"ekf": {"mode": "odometry"}}))
    p.step(OdometryReading(0.0, 5.0, 5.0, math.pi / 2, 0, 0, 0, 10))
    p.step(OdometryReading(1.0, 5.0, 6.0, math.pi / 2, 0, 0, 0, 11))
    np.testing.assert_allclose(p.pose, [1.0, 0.0, 0.0], atol=1e-12)


def test_increment_mode_follows_odometry_and_northstar_offset_is_found():
    params = Params.model_validate(
        {
            "ekf": {
                "heading_align_readings": 5,
                "heading_align_distance_m": 0.05,
                "heading_window_m": 0,
            }
        }
    )
    p = Pipeline(params)
    off = math.radians(37)
    for k in range(50):
        t = 0.1 * k
        p.step(OdometryReading(t, 0.02 * k, 0.0, 0.0, 0.2, 0, 0, k))
        p.step(HeadingReading(t + 0.01, off, 9.0, 9.0, 2, True))
    assert p.alignment.offset == pytest.approx(off)
    np.testing.assert_allclose(p.pose, [0.98, 0.0, 0.0], atol=1e-6)
    assert p.estimator.heading_stats.accepted == 45
    assert len(p.northstar_trajectory) == 45


def test_thesis_mode_predicts_from_commands_and_corrects_with_odometry():
    params = Params.model_validate({"ekf": {"mode": "thesis", "r_x": 1e-10, "r_y": 1e-10}})
    p = Pipeline(params)
    p.step(DriveCommand(0.0, 0.5, 0.0, 0.0))  # commanded 0.5 m/s ...
    for k in range(11):
        p.step(OdometryReading(0.1 * k, 0.02 * k, 0.0, 0.0, 0.2, 0, 0, k))  # ... drove 0.2
    assert p.pose[0] == pytest.approx(0.2, abs=1e-3)  # the tight R trusts the odometry


def test_mode_switch_at_run_time_keeps_the_pose():
    events = list(corridor_stream(4.0))
    p = Pipeline(Params.model_validate({"ekf": {"mode": "odometry"}}))
    for ev in events[:80]:
        p.step(ev)
    before = p.pose.copy()
    p.step(ParamChange(2.0, {"ekf": {"mode": "increment"}}))
    np.testing.assert_allclose(p.pose, before)
    for ev in events[80:]:
        p.step(ev)
    assert p.params.ekf.mode == "increment"
    np.testing.assert_allclose(p.pose, [0.78, 0.0, 0.0], atol=1e-6)


def test_navigator_commands_and_bumper_stop():
    p = Pipeline()
    p.navigator.start_autonomous(0.0)
    cmd = p.step(OdometryReading(0.0, 0, 0, 0, 0, 0, 0, 0))
    assert (cmd.vx, cmd.omega) == (0.2, 0.0)
    cmd = p.step(IrReading(0.05, (0.1,) + (0.3,) * 8))
    assert cmd.omega > 0 and cmd.vx == 0.0
    cmd = p.step(BumperReading(0.1, True))
    assert (cmd.vx, cmd.vy, cmd.omega) == (0.0, 0.0, 0.0)
    assert p.navigator.state is NavState.ESTOP


def test_invalid_param_change_is_rejected_and_nothing_applied():
    p = Pipeline()
    with pytest.raises(ValueError):
        p.step(ParamChange(0.0, {"ekf": {"r_theta": -1.0, "r_x": 0.5}}))
    assert p.params.ekf.r_x == Params().ekf.r_x


def test_non_events_are_refused():
    with pytest.raises(TypeError, match="not a pipeline event"):
        Pipeline().step("scan")


def test_a_mount_change_applies_to_the_next_scans():
    """The beam geometry is cached per angle set and mount: a new mount must replace it."""
    events = list(corridor_stream(4.0))
    events.insert(
        next(i for i, ev in enumerate(events) if ev.t >= 2.0),
        ParamChange(2.0, {"laser": {"mount": {"z": 0.5}}}),
    )
    p = run(events)
    pts, t = p.map.points(), p.map.field("t")
    ceiling = np.abs(pts[:, 1]) < 1.1  # off the walls (|y| = 1.2)
    assert np.allclose(pts[ceiling & (t < 1.9), 2], 3.0, atol=6e-4)  # ranges kept to 1 mm
    assert np.allclose(pts[ceiling & (t > 2.1), 2], 3.1, atol=6e-4)


def _standing_still(n_scans: int, person_at: int | None = None, noise_m: float = 0.01):
    """A robot standing in the corridor: scans with range noise (s.d. ``noise_m``); in scan
    ``person_at`` a person 1 m away covers 60 beams."""
    rng = np.random.default_rng(7)
    events = list(corridor_stream(n_scans / 10.0, speed=0.0))
    k = 0
    for ev in events:
        if isinstance(ev, LaserScan):
            ev.ranges_m[:] += rng.normal(0.0, noise_m, ev.ranges_m.size)
            if k == person_at:
                ev.ranges_m[200:260] = 1.0
            k += 1
    return events


def test_no_new_map_points_while_standing_still_and_nothing_changes():
    p = run(_standing_still(50))
    per_scan = len(p.map)
    assert p.counts.scans == 50 and p.counts.scans_static == 49  # only the first is mapped
    assert per_scan > 400
    off = Params().updated({"laser": {"skip_static_scans": False}})
    assert len(run(_standing_still(50), off).map) == 50 * per_scan  # the parameter


def test_a_person_walking_by_is_mapped_while_standing_still():
    p = run(_standing_still(30, person_at=10))
    # scan 0, the person's scan 10 and scan 11 (the person gone again) add points
    assert p.counts.scans_static == 27
    scans = np.unique(p.map.field("scan"))
    np.testing.assert_array_equal(scans, [0, 10, 11])
    person = p.map.points()[p.map.field("scan") == 10]
    assert np.sum(np.isclose(np.linalg.norm(person[:, 1:] - [0.0, 0.40], axis=1), 1.0)) >= 50


def test_driving_maps_every_scan():
    # in an ideal box corridor every scan has the same ranges: only the motion tells
    assert run(corridor_stream(3.0, speed=0.2)).counts.scans_static == 0
    # creeping at 3 mm per scan: compared with the last *mapped* scan, so motion adds up
    assert run(corridor_stream(3.0, speed=0.03)).counts.scans_static == 15
