"""Synthetic plan-view worlds for landmark and SLAM tests: wall segments, routes, side rays.

A world is a (M x 4) array of wall segments (x0, y0, x1, y1) [m]. A route is a (N x 3) array
of true poses (x, y, theta) at the scan rate. :func:`side_hits` casts the push-broom laser's
two horizontal beams (robot +y = left, -y = right) against the walls, which is exactly what
the wall-base reduction yields for vertical walls.
"""

from __future__ import annotations

import itertools

import numpy as np

from drivers.angles import wrap_angle
from server.core.landmarks.wall_base import LEFT, RIGHT, WallBaseSequences

MAX_RANGE_M = 4.0


def cast(
    origins: np.ndarray, directions: np.ndarray, walls: np.ndarray, max_range: float = MAX_RANGE_M
) -> tuple[np.ndarray, np.ndarray]:
    """First hit of each ray (origin N x 2, unit direction N x 2): points (N x 2), ranges (N,).

    Ranges are NaN where no wall is hit within ``max_range``.
    """
    p, e = walls[:, :2], walls[:, 2:] - walls[:, :2]
    w = p[None, :, :] - origins[:, None, :]
    den = directions[:, None, 0] * e[None, :, 1] - directions[:, None, 1] * e[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * e[None, :, 1] - w[..., 1] * e[None, :, 0]) / den
        s = (w[..., 0] * directions[:, None, 1] - w[..., 1] * directions[:, None, 0]) / den
    ok = np.isfinite(t) & (t > 1e-9) & (s >= 0.0) & (s <= 1.0)
    t = np.where(ok, t, np.inf)
    r = t.min(axis=1)
    r = np.where(r <= max_range, r, np.nan)
    return origins + directions * r[:, None], r


def side_hits(
    poses: np.ndarray, walls: np.ndarray, code: int, noise_m: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Wall-base hits of one side for each pose, with range noise; NaN rows for no hit."""
    ang = poses[:, 2] + (np.pi / 2 if code == LEFT else -np.pi / 2)
    d = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    _, r = cast(poses[:, :2], d, walls)
    r = r + rng.normal(0.0, noise_m, r.shape)
    return poses[:, :2] + d * r[:, None], r


def drive(
    start: tuple[float, float, float],
    legs: list[tuple[str, float]],
    step_m: float = 0.02,
    step_rad: float = 0.03,
) -> np.ndarray:
    """Poses along a route of legs ("forward", metres) and ("turn", radians, CCW positive)."""
    x, y, th = start
    out = [(x, y, th)]
    for kind, amount in legs:
        if kind == "forward":
            n = max(1, round(abs(amount) / step_m))
            for _ in range(n):
                x += amount / n * np.cos(th)
                y += amount / n * np.sin(th)
                out.append((x, y, th))
        else:
            n = max(1, round(abs(amount) / step_rad))
            for _ in range(n):
                th += amount / n
                out.append((x, y, th))
    return np.array(out)


def sequences_from(
    poses: np.ndarray, walls: np.ndarray, noise_m: float = 0.005, seed: int = 0
) -> WallBaseSequences:
    """A :class:`WallBaseSequences` as mapping with these (true) poses would fill it."""
    rng = np.random.default_rng(seed)
    seq = WallBaseSequences()
    scan = np.arange(len(poses), dtype=float)
    for code in (LEFT, RIGHT):
        xy, r = side_hits(poses, walls, code, noise_m, rng)
        ok = np.isfinite(r)
        rows = np.column_stack([xy, np.zeros(len(r)), r, scan, scan * 0.1])[ok]
        seq.append_points(code, rows)
    seq.n_scans = len(poses)
    return seq


#: An L-shaped corridor, 2 m wide: along +x to x = 10, then left along +y. The left wall has
#: an open door (x 5.0-5.9), its leaf hinged at (5, 1) swung 60 deg into the room; the right
#: wall has one (x 3.0-3.9), its leaf hinged at (3.9, -1) swung 30 deg into the corridor.
#: True corners: the inner (9, 1) and the outer (11, -1).
DOOR_LEAF = 0.9
L_WALLS = np.array(
    [
        [-1.0, 1.0, 5.0, 1.0],
        [5.9, 1.0, 9.0, 1.0],
        [
            5.0,
            1.0,
            5.0 + DOOR_LEAF * np.cos(np.radians(60)),
            1.0 + DOOR_LEAF * np.sin(np.radians(60)),
        ],
        [9.0, 1.0, 9.0, 9.0],
        [-1.0, -1.0, 3.0, -1.0],
        [3.9, -1.0, 11.0, -1.0],
        [
            3.9,
            -1.0,
            3.9 - DOOR_LEAF * np.cos(np.radians(30)),
            -1.0 + DOOR_LEAF * np.sin(np.radians(30)),
        ],
        [11.0, -1.0, 11.0, 9.0],
        [-1.0, -1.0, -1.0, 1.0],
    ]
)
L_TRUE_WALLS = L_WALLS[[0, 1, 3, 4, 5, 7, 8]]
L_TRUE_CORNERS = np.array([[9.0, 1.0], [11.0, -1.0]])
L_ROUTE = [("forward", 10.0), ("turn", np.pi / 2), ("forward", 7.0)]


def observations(
    poses: np.ndarray, walls: np.ndarray, noise_m: float = 0.005, seed: int = 0
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per pose: the wall-base points (k x 2) in the robot frame and their side codes (k,)."""
    rng = np.random.default_rng(seed)
    hits = {code: side_hits(poses, walls, code, noise_m, rng) for code in (LEFT, RIGHT)}
    out = []
    for k, (x, y, th) in enumerate(poses):
        c, s = np.cos(th), np.sin(th)
        pts, sides = [], []
        for code in (LEFT, RIGHT):
            xy, r = hits[code]
            if np.isfinite(r[k]):
                d = xy[k] - (x, y)
                pts.append((c * d[0] + s * d[1], -s * d[0] + c * d[1]))
                sides.append(code)
        out.append((np.array(pts).reshape(-1, 2), np.array(sides, dtype=int)))
    return out


def drifting_increments(
    poses: np.ndarray,
    turn_scale: float = 1.005,
    heading_bias_per_m: float = 0.001,
    length_scale: float = 1.01,
    heading_noise: float = 0.0005,
    seed: int = 1,
) -> np.ndarray:
    """Odometry increments (dx, dy, dtheta) in the robot frame, with the systematic errors of
    real omni wheels: turns over-counted, a heading bias per metre, a length scale."""
    rng = np.random.default_rng(seed)
    out = []
    for a, b in itertools.pairwise(poses):
        dth = wrap_angle(float(b[2] - a[2]))
        m = a[2] + 0.5 * dth
        g = b[:2] - a[:2]
        dx = np.cos(m) * g[0] + np.sin(m) * g[1]
        dy = -np.sin(m) * g[0] + np.cos(m) * g[1]
        ds = float(np.hypot(dx, dy))
        dth_o = dth * turn_scale + heading_bias_per_m * ds + rng.normal(0.0, heading_noise)
        out.append((dx * length_scale, dy * length_scale, dth_o))
    return np.array(out)
