"""Measuring and the floor plan: geometry only (no viser), used by :mod:`web.tools`.

**Snapping a click.** A click is a ray o + s d (s >= 0, |d| = 1, world frame). For each
map point p shown: s = (p - o) . d (along the ray) and the perpendicular distance
e = |(p - o) - s d|. The candidates are the points in front (s > 0) with
e <= e_min + SNAP_TOL_M + k s (the best perpendicular distance, with a tolerance that
grows with distance as a pixel does: k [m/m] is a few pixels of the camera that clicked,
:func:`web.tools.snap_tolerance_per_m`, else SNAP_TOL_PER_M); of those, the nearest along
the ray (smallest s) is taken, so a click picks the surface in front, not a point behind it.

**Floor plan.** viser's camera is a perspective one; the floor plan looks straight down
with a narrow field of view (:data:`PLAN_FOV_DEG`) from high enough to see the whole map:
h = (extent / 2) / tan(fov / 2) x margin. Between the floor and a 3 m ceiling the scale
then differs by 3 m / h, under 1 % for a 20 m corridor: near enough to orthographic to
read distances off the metre grid and the scale bar.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SNAP_TOL_M = 0.02
SNAP_TOL_PER_M = 0.005
PLAN_FOV_DEG = 8.0
PLAN_MARGIN = 1.15


def snap(
    points: np.ndarray,
    origin: np.ndarray,
    direction: np.ndarray,
    tol_per_m: float = SNAP_TOL_PER_M,
) -> int | None:
    """Index of the point ``points`` (N, 3) a click ray picks (module docstring: k is
    ``tol_per_m`` [m/m]), None when no point lies in front of the ray."""
    if len(points) == 0:
        return None
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    rel = points.astype(float) - np.asarray(origin, dtype=float)
    s = rel @ d
    e = np.linalg.norm(rel - s[:, None] * d, axis=1)
    front = s > 0
    if not front.any():
        return None
    e = np.where(front, e, np.inf)
    cand = e <= e.min() + SNAP_TOL_M + tol_per_m * np.where(front, s, 0.0)
    idx = np.flatnonzero(cand)
    return int(idx[np.argmin(s[idx])])


@dataclass(frozen=True)
class Measurement:
    """Two picked points a, b [m] (world frame)."""

    a: np.ndarray
    b: np.ndarray

    @property
    def delta(self) -> np.ndarray:
        """b - a: (dx, dy, dz) [m]."""
        return self.b - self.a

    @property
    def distance(self) -> float:
        """|b - a| [m]."""
        return float(np.linalg.norm(self.delta))

    def text(self) -> str:
        """The panel's Markdown: distance and dx, dy, dz."""
        dx, dy, dz = self.delta
        return (
            f"**Distance:** {self.distance:.3f} m  \n"
            f"dx {dx:+.3f} m · dy {dy:+.3f} m · dz {dz:+.3f} m"
        )


@dataclass(frozen=True)
class PlanView:
    """The floor-plan camera: above ``centre`` (x, y) at ``height`` [m], looking down,
    +y up on the screen, field of view ``fov`` [rad]."""

    centre: tuple[float, float]
    height: float
    fov: float


def plan_view(
    x_min: float, x_max: float, y_min: float, y_max: float, aspect: float = 1.5
) -> PlanView:
    """The camera that shows the box [x_min, x_max] x [y_min, y_max] [m] from above on a
    screen of width / height ``aspect`` (viser's fov is the vertical one)."""
    fov = math.radians(PLAN_FOV_DEG)
    half = max((y_max - y_min) / 2.0, (x_max - x_min) / (2.0 * aspect), 1.0)
    height = PLAN_MARGIN * half / math.tan(fov / 2.0)
    return PlanView(((x_min + x_max) / 2.0, (y_min + y_max) / 2.0), height, fov)


def scale_bar_length(width_m: float) -> float:
    """A round scale bar length [m] (1, 2 or 5 x 10^k) about a fifth of ``width_m``."""
    target = max(width_m / 5.0, 0.1)
    exp = 10.0 ** math.floor(math.log10(target))
    for step in (1.0, 2.0, 5.0, 10.0):
        if step * exp >= target:
            return step * exp
    return 10.0 * exp


def scale_bar_segments(x0: float, y0: float, length: float, z: float = 0.05) -> np.ndarray:
    """Line segments (K, 2, 3) float32 of a scale bar from (x0, y0) along +x, ``length``
    [m] long, with a tick at every metre (or every tenth of the bar if shorter)."""
    step = 1.0 if length >= 2.0 else length / 10.0
    ticks = np.arange(0.0, length + 1e-9, step)
    bar = [[[x0, y0, z], [x0 + length, y0, z]]]
    tick = 0.15 * max(length / 5.0, 0.2)
    bar += [[[x0 + t, y0, z], [x0 + t, y0 + tick, z]] for t in ticks]
    return np.array(bar, dtype=np.float32)
