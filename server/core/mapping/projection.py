"""Laser scan + robot pose + laser mount -> 3D world points (the thesis's "Laser").

Frames: beam i of a scan has angle ``a_i`` in the laser's scan plane and range ``r_i``; in
the laser frame it hits ``p_L = r_i (cos a_i, sin a_i, 0)``. The mount (4x4, robot <-
laser, :meth:`server.core.params.LaserMount.matrix`) takes it to the robot frame,
``p_R = R_m p_L + t_m``, and the robot pose ``(x, y, theta)`` at the beam's time to the
world frame::

    X = x + cos(theta) p_R.x - sin(theta) p_R.y
    Y = y + sin(theta) p_R.x + cos(theta) p_R.y
    Z = p_R.z

For the default push-broom mount (laser x up, laser y to the robot's left) and the thesis's
beam angle ``beta = a + pi/2``, this is the thesis's ``rho = -r cos(beta)``,
``X = x - rho sin(theta)``, ``Y = y + rho cos(theta)``, ``Z = r sin(beta)`` plus the
mounting height and offsets the thesis ignored.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from server.core.events import LaserScan

#: Beam side codes (:attr:`BeamGeometry.sides`): looking to the robot's left or right.
LEFT, RIGHT = 1, -1


def valid_beams(scan: LaserScan, min_range: float, max_range: float) -> np.ndarray:
    """Indices of beams with a finite range in [min_range, max_range] [m]."""
    r = scan.ranges_m
    ok = np.isfinite(r) & (r >= min_range) & (r <= max_range)  # NaN compares False, silently
    return ok.nonzero()[0]  # np.flatnonzero's result, without its Python wrapper


@dataclass(frozen=True, eq=False)
class BeamGeometry:
    """What every scan with the same beam angles shares under one mount, computed once.

    ``directions`` (N, 3): beam i's unit direction in the robot frame,
    ``R_m (cos a_i, sin a_i, 0)``; ``elevations`` (N,) [rad]: its angle above the robot's
    horizontal plane, ``asin(d_z)``; ``sides`` (N,) int8: 1 when the beam looks to the
    robot's left (``d_y > 1e-9``), -1 to its right (``d_y < -1e-9``), 0 neither. A beam's
    end point in the robot frame is then ``p_R = r_i d_i + t_m``. ``directions`` is kept in
    column-major order, so that ``directions.T`` is a contiguous (3, N) array whose rows a
    scan's valid beams are gathered from (:func:`scan_in_robot_frame`).
    """

    angles: np.ndarray
    mount: np.ndarray
    directions: np.ndarray
    elevations: np.ndarray
    sides: np.ndarray

    @classmethod
    def of(cls, angles: np.ndarray, mount: np.ndarray) -> BeamGeometry:
        """The geometry of beam ``angles`` [rad] under the 4x4 ``mount`` (robot <- laser)."""
        angles = np.array(angles, dtype=float)
        mount = np.array(mount, dtype=float)
        d_l = np.column_stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)])
        d_r = np.asfortranarray(d_l @ mount[:3, :3].T)
        y = d_r[:, 1]
        sides = np.where(y > 1e-9, LEFT, np.where(y < -1e-9, RIGHT, 0)).astype(np.int8)
        return cls(angles, mount, d_r, np.arcsin(np.clip(d_r[:, 2], -1.0, 1.0)), sides)

    def fits(self, angles: np.ndarray, mount: np.ndarray) -> bool:
        """Whether this geometry holds for a scan with ``angles`` under ``mount``."""
        return (
            angles.shape == self.angles.shape
            and np.array_equal(angles, self.angles)
            and np.array_equal(mount, self.mount)
        )


@dataclass(frozen=True, eq=False)
class RobotFrameScan:
    """A scan's valid beams in the robot frame: what projection and the wall-base reduction
    both start from.

    ``beams`` (k,) indices into the scan; ``ranges_m`` (k,) [m]; ``times`` (k,) [s], beam i
    measured at ``t + i * time_increment``; ``points`` (k, 3) [m] robot frame;
    ``elevations`` (k,) [rad] and ``sides`` (k,) as :class:`BeamGeometry`. ``columns``
    (5, k) float64: x, y, z, range and time by rows (contiguous; what the wall-base
    reduction gathers from), made from the other fields when not given;
    :func:`scan_in_robot_frame` builds it first, ``points`` and ``times`` are views of it.
    """

    beams: np.ndarray
    ranges_m: np.ndarray
    times: np.ndarray
    points: np.ndarray
    elevations: np.ndarray
    sides: np.ndarray
    columns: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.columns is None:
            rows = np.vstack([np.asarray(self.points, dtype=float).T, self.ranges_m, self.times])
            object.__setattr__(self, "columns", rows)


def scan_in_robot_frame(
    scan: LaserScan, geometry: BeamGeometry, min_range: float, max_range: float
) -> RobotFrameScan:
    """The beams of ``scan`` with a finite range in [min_range, max_range] [m], in the robot
    frame of ``geometry`` (which must fit the scan's angles)."""
    beams = valid_beams(scan, min_range, max_range)
    ranges = scan.ranges_m[beams]
    # p_R = r_i d_i + t_m by coordinate rows (3, k): a gather and two products along the
    # beams, several times faster than the same arithmetic on (k, 3) rows of three
    columns = np.empty((5, beams.size))
    geometry.directions.T.take(beams, axis=1, out=columns[:3])
    columns[3] = ranges
    columns[:3] *= columns[3]
    columns[:3] += geometry.mount[:3, 3:]
    np.multiply(beams, scan.time_increment, out=columns[4])
    columns[4] += scan.t
    return RobotFrameScan(
        beams=beams,
        ranges_m=ranges,
        times=columns[4],
        points=columns[:3].T,
        elevations=geometry.elevations[beams],
        sides=geometry.sides[beams],
        columns=columns,
    )


def robot_to_world(p_r: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Robot-frame points (N, 3) to the world with poses (N, 3) or one pose (3,)."""
    poses = np.broadcast_to(poses, (p_r.shape[0], 3)) if poses.ndim == 1 else poses
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    out = np.empty_like(p_r, dtype=np.float32)
    out[:, 0] = poses[:, 0] + c * p_r[:, 0] - s * p_r[:, 1]
    out[:, 1] = poses[:, 1] + s * p_r[:, 0] + c * p_r[:, 1]
    out[:, 2] = p_r[:, 2]
    return out
