"""A synthetic event stream: a straight drive down an ideal box corridor.

For tests and benchmarks that need realistic event rates without the simulator: the robot
drives along +x at ``speed`` [m/s] in a corridor with walls at y = +-``half_width`` [m],
floor z = 0 and ceiling z = ``ceiling`` [m]. Odometry, IR and NorthStar headings at
``rate_hz``; laser scans of ``beams`` beams across the vertical half plane (steps 128..640
of an URG-04LX for 513 beams) every 1 / ``rate_hz`` s, ranges computed exactly for the
default push-broom mount at ``laser_z`` [m]. Odometry and headings are noise free; with
``drift_rad_per_m`` the odometry curves by that much heading per metre driven (as unequal
wheel radii make it), heading ``phi = kappa s`` after ``s`` metres at ``(sin(phi) / kappa,
(1 - cos(phi)) / kappa)``, while the scans and headings still see the straight drive.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from server.core.events import Event, HeadingReading, IrReading, LaserScan, OdometryReading
from server.core.mapping.mapstore import MapStore
from server.core.mapping.projection import BeamGeometry

STEP_RAD = 2 * math.pi / 1024


def corridor_ranges(
    angles: np.ndarray, half_width: float, ceiling: float, laser_z: float
) -> np.ndarray:
    """Ranges [m] from a push-broom laser at height ``laser_z`` to the corridor's box
    (beam angle a from vertical: up for a = 0, left for a = +pi/2)."""
    up, side = np.cos(angles), np.sin(angles)
    with np.errstate(divide="ignore"):
        to_wall = np.where(np.abs(side) > 1e-9, half_width / np.abs(side), np.inf)
        to_plane = np.where(up > 1e-9, (ceiling - laser_z) / up, np.inf)
        to_plane = np.where(up < -1e-9, laser_z / -up, to_plane)
    return np.minimum(to_wall, to_plane)


def corridor_stream(
    duration_s: float,
    rate_hz: float = 10.0,
    speed: float = 0.2,
    beams: int = 513,
    half_width: float = 1.2,
    ceiling: float = 3.0,
    laser_z: float = 0.40,
    drift_rad_per_m: float = 0.0,
) -> Iterator[Event]:
    """Yield the events of the drive in time order (see the module docstring)."""
    first = 384 - beams // 2
    angles = (np.arange(first, first + beams) - 384) * STEP_RAD
    ranges = corridor_ranges(angles, half_width, ceiling, laser_z)
    dt = 1.0 / rate_hz
    free = (0.30,) * 9
    for k in range(round(duration_s * rate_hz)):
        t = k * dt
        s, kappa = speed * t, drift_rad_per_m
        phi = kappa * s
        x, y = (math.sin(phi) / kappa, (1.0 - math.cos(phi)) / kappa) if kappa else (s, 0.0)
        yield OdometryReading(t, x, y, phi, speed, 0.0, kappa * speed, k)
        yield IrReading(t + 0.001, free)
        yield HeadingReading(t + 0.002, 0.0, 0.0, 0.0, 2, True)
        yield LaserScan(t + 0.003, angles, ranges.copy(), 0.1 / 1024, 0.1)


def append_points(
    store: MapStore, xyz: np.ndarray, scan: int = 0, t0: float = 0.0, dt: float = 0.0
) -> None:
    """Append the world points ``xyz`` (N, 3) [m] to ``store`` as one scan (for tests and
    benchmarks of what reads a map): beam i of a laser at the origin, robot at the origin,
    points along ``xyz[i]`` at range ``|xyz[i]|`` (kept to the millimetre, so the point
    comes back within 0.5 mm), measured at ``t0 + i dt`` [s]. No point may be at the origin."""
    xyz = np.asarray(xyz, dtype=float)
    r = np.linalg.norm(xyz, axis=1)
    d = xyz / r[:, None]
    n = len(xyz)
    geometry = BeamGeometry(
        np.arange(n, dtype=float), np.eye(4), d, np.arcsin(d[:, 2]), np.zeros(n, np.int8)
    )
    t_end = t0 + (n - 1) * dt
    store.append(scan, t0, dt, geometry, np.arange(n), r, (t0, t_end), np.zeros((2, 3)))
