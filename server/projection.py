"""Laser scan + robot pose + laser mount -> 3D world points (the seed's "Laser").

Frames: beam i of a scan has angle ``a_i`` in the laser's scan plane and range ``r_i``; in
the laser frame it hits ``p_L = r_i (cos a_i, sin a_i, 0)``. The mount (4x4, robot <-
laser, :meth:`server.params.LaserMount.matrix`) takes it to the robot frame,
``p_R = R_m p_L + t_m``, and the robot pose ``(x, y, theta)`` at the beam's time to the
world frame::

    X = x + cos(theta) p_R.x - sin(theta) p_R.y
    Y = y + sin(theta) p_R.x + cos(theta) p_R.y
    Z = p_R.z

For the default push-broom mount (laser x up, laser y to the robot's left) and the seed's
beam angle ``beta = a + pi/2``, this is the seed's ``rho = -r cos(beta)``,
``X = x - rho sin(theta)``, ``Y = y + rho cos(theta)``, ``Z = r sin(beta)`` plus the
mounting height and offsets the seed ignored.
"""

from __future__ import annotations

import numpy as np

from server.events import LaserScan


def valid_beams(scan: LaserScan, min_range: float, max_range: float) -> np.ndarray:
    """Indices of beams with a finite range in [min_range, max_range] [m]."""
    r = scan.ranges_m
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(r) & (r >= min_range) & (r <= max_range)
    return np.flatnonzero(ok)


def beams_in_robot_frame(angles: np.ndarray, ranges: np.ndarray, mount: np.ndarray) -> np.ndarray:
    """Beam end points (N, 3) [m] in the robot frame for the 4x4 ``mount``."""
    p_l = np.empty((angles.size, 3))
    p_l[:, 0] = ranges * np.cos(angles)
    p_l[:, 1] = ranges * np.sin(angles)
    p_l[:, 2] = 0.0
    return p_l @ mount[:3, :3].T + mount[:3, 3]


def robot_to_world(p_r: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Robot-frame points (N, 3) to the world with poses (N, 3) or one pose (3,)."""
    poses = np.broadcast_to(poses, (p_r.shape[0], 3)) if poses.ndim == 1 else poses
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    out = np.empty_like(p_r, dtype=np.float32)
    out[:, 0] = poses[:, 0] + c * p_r[:, 0] - s * p_r[:, 1]
    out[:, 1] = poses[:, 1] + s * p_r[:, 0] + c * p_r[:, 1]
    out[:, 2] = p_r[:, 2]
    return out


def beam_elevations(angles: np.ndarray, mount: np.ndarray) -> np.ndarray:
    """Elevation [rad] of each beam direction above the robot's horizontal plane."""
    d = np.column_stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)])
    d_r = d @ mount[:3, :3].T
    return np.arcsin(np.clip(d_r[:, 2], -1.0, 1.0))


def project_scan(
    scan: LaserScan,
    poses: np.ndarray,
    mount: np.ndarray,
    min_range: float,
    max_range: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Project one scan to world points.

    ``poses`` is one pose (3,) for the whole scan or one per beam (len(scan.angles), 3),
    for per-beam motion de-skew. Returns ``(points, beams)``: the world points (M, 3)
    float32 of the valid beams and their indices into the scan.
    """
    beams = valid_beams(scan, min_range, max_range)
    p_r = beams_in_robot_frame(scan.angles[beams], scan.ranges_m[beams], mount)
    beam_poses = poses if poses.ndim == 1 else poses[beams]
    return robot_to_world(p_r, beam_poses), beams
