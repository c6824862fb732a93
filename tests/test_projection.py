"""Laser projection: points land where the geometry says, for several poses and mounts."""

import math

import numpy as np
import pytest

from server.core.events import LaserScan
from server.core.mapping.projection import BeamGeometry, robot_to_world, scan_in_robot_frame
from server.core.params import LaserMount

STEP = 2 * math.pi / 1024


def scan_of(ranges, angles=None):
    ranges = np.asarray(ranges, dtype=float)
    if angles is None:
        angles = (np.arange(ranges.size) - ranges.size // 2) * STEP
    return LaserScan(0.0, np.asarray(angles, dtype=float), ranges, 0.1 / 1024, 0.1)


def project_scan(scan, poses, mount, min_range, max_range):
    """The pipeline's projection: the scan in the robot frame under ``mount``, then to the
    world with one pose (3,) or one per beam (len(scan.angles), 3); (points, beams)."""
    rf = scan_in_robot_frame(scan, BeamGeometry.of(scan.angles, mount), min_range, max_range)
    return robot_to_world(rf.points, poses if poses.ndim == 1 else poses[rf.beams]), rf.beams


def test_default_mount_matches_the_original_systems_equations():
    """docs/original-system.md: beta = a + pi/2, rho = -r cos(beta), X = x - rho sin th,
    Y = y + rho cos th, Z = r sin(beta) (+ the mounting height the thesis ignored)."""
    mount = LaserMount(z=0.4)
    angles = np.radians(np.linspace(-90, 90, 513))
    r = np.linspace(0.5, 3.5, 513)
    for pose in [(0.0, 0.0, 0.0), (2.0, -1.0, 0.7), (-3.0, 4.0, -2.5)]:
        pts, beams = project_scan(scan_of(r, angles), np.array(pose), mount.matrix(), 0.02, 4.0)
        assert beams.size == 513
        beta = angles + math.pi / 2
        rho = -r * np.cos(beta)
        x, y, th = pose
        np.testing.assert_allclose(pts[:, 0], x - rho * math.sin(th), atol=1e-5)
        np.testing.assert_allclose(pts[:, 1], y + rho * math.cos(th), atol=1e-5)
        np.testing.assert_allclose(pts[:, 2], r * np.sin(beta) + 0.4, atol=1e-5)


def test_flat_ceiling_gives_one_height_across_the_scan():
    mount = LaserMount(z=0.35)
    h = 3.0 - 0.35  # ceiling 3.0 m above the floor
    angles = np.radians(np.linspace(-60, 60, 300))
    ranges = h / np.cos(angles)  # beam a from vertical hits z = h above the laser
    pts, _ = project_scan(
        scan_of(ranges, angles), np.array([1.0, 1.0, 0.3]), mount.matrix(), 0.02, 10
    )
    np.testing.assert_allclose(pts[:, 2], 3.0, atol=1e-5)


def test_walls_of_a_corridor_for_a_robot_heading_along_y():
    """Heading +y in a corridor with walls at x = -1.2 and x = +1.2: the left beam
    (+90 deg) hits the wall at x = -1.2 (left of a robot facing +y), the right one x = +1.2."""
    mount = LaserMount(z=0.4, x=0.1)
    pts, _ = project_scan(
        scan_of([1.2, 1.2], np.radians([90.0, -90.0])),
        np.array([0.0, 5.0, math.pi / 2]),
        mount.matrix(),
        0.02,
        4.0,
    )
    np.testing.assert_allclose(pts[0], [-1.2, 5.1, 0.4], atol=1e-6)
    np.testing.assert_allclose(pts[1], [1.2, 5.1, 0.4], atol=1e-6)


def test_horizontal_forward_mount_and_yawed_mount():
    # a conventional horizontal laser looking forward, 0.2 m ahead of the centre
    flat = LaserMount(x=0.2, z=0.3, pitch=0.0)
    pts, _ = project_scan(scan_of([2.0], [0.0]), np.array([1.0, 0.0, 0.0]), flat.matrix(), 0, 4)
    np.testing.assert_allclose(pts[0], [3.2, 0.0, 0.3], atol=1e-6)
    # the same laser yawed 90 deg looks to the robot's left
    left = LaserMount(z=0.3, pitch=0.0, yaw=math.pi / 2)
    pts, _ = project_scan(scan_of([2.0], [0.0]), np.array([0.0, 0.0, 0.0]), left.matrix(), 0, 4)
    np.testing.assert_allclose(pts[0], [0.0, 2.0, 0.3], atol=1e-6)


def test_invalid_and_out_of_window_ranges_are_dropped():
    r = [np.nan, 0.01, 1.0, 4.5, 2.0]
    pts, beams = project_scan(scan_of(r), np.zeros(3), LaserMount().matrix(), 0.02, 4.0)
    assert beams.tolist() == [2, 4]
    assert pts.dtype == np.float32 and pts.shape == (2, 3)


def test_per_beam_poses_deskew():
    """The robot moves 0.1 m along x during the scan: each beam uses its own pose."""
    angles = np.radians([90.0, 90.0])
    poses = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    pts, _ = project_scan(scan_of([1.0, 1.0], angles), poses, LaserMount().matrix(), 0, 4)
    np.testing.assert_allclose(pts[:, 0], [0.0, 0.1], atol=1e-7)


def test_beam_geometry_of_the_push_broom():
    angles = np.radians([-90.0, 0.0, 45.0, 90.0])
    g = BeamGeometry.of(angles, LaserMount().matrix())
    np.testing.assert_allclose(np.degrees(g.elevations), [0.0, 90.0, 45.0, 0.0], atol=1e-9)
    # -90 deg looks to the robot's right, +90 deg to its left, 0 deg straight up
    np.testing.assert_allclose(g.directions[[0, 3], 1], [-1.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(g.directions[1], [0.0, 0.0, 1.0], atol=1e-12)
    assert g.fits(angles.copy(), LaserMount().matrix())
    assert not g.fits(angles[:3], LaserMount().matrix())
    assert not g.fits(angles + 1e-9, LaserMount().matrix())
    assert not g.fits(angles, LaserMount(z=0.5).matrix())
    assert LaserMount().rotation() @ np.array([1.0, 0, 0]) == pytest.approx([0, 0, 1])
