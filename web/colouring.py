"""How map points are coloured and cut: colour modes with their legends, and sections.

Colour modes (``MapStyle.color_mode``), each a linear scale through :data:`RAMP` (blue,
cyan, green, yellow, red) from ``lo`` to ``hi``, clipped:

- ``height``: z [m] from ``z_min`` to ``z_max`` (floor to ceiling);
- ``time``: the time the point was measured [s], from the map's first point over
  ``time_span_s`` (the span steps up by doubling as the run grows, so colours already
  sent stay right until the next step);
- ``range``: the laser range of the point's beam [m], 0 to ``range_max_m``;
- ``wall distance``: the horizontal distance [m] from the point to the nearest wall
  landmark segment, 0 to ``wall_max_m`` (what does not belong to a wall stands out: doors,
  people, clutter); with no wall yet every point shows the far end;
- ``along-track σ``: the standard deviation of the pose estimate along the direction of
  travel at the time the point was measured [m], 0 to ``along_max_m``
  (:class:`server.core.mapping.trajectory.PoseStdLog`): where the map may be stretched or
  shifted along the corridor; grey (``single_rgb``) in a mode with no covariance;
- ``single``: one colour.

A :class:`Section` keeps the points inside a height band and an axis-aligned clip box
(world frame, metres); infinite bounds keep everything.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from server.core.mapping.trajectory import PoseStdLog

#: Colour stops of every scale (blue, cyan, green, yellow, red), low to high.
RAMP = np.array(
    [[48, 18, 160], [30, 160, 230], [50, 200, 80], [240, 220, 40], [220, 40, 30]], dtype=float
)
COLOR_MODES: tuple[str, ...] = (
    "height",
    "time",
    "range",
    "wall distance",
    "along-track σ",
    "single",
)
#: The smallest span [s] of the time scale.
TIME_SPAN_MIN_S = 60.0


def ramp_colors(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """RGB uint8 (N, 3): f = (v - lo) / (hi - lo) clipped to [0, 1], interpolated linearly
    between the equally spaced :data:`RAMP` stops."""
    span = hi - lo if hi > lo else 1.0
    f = np.clip((np.asarray(values, dtype=float) - lo) / span, 0.0, 1.0)
    xs = np.linspace(0.0, 1.0, len(RAMP))
    rgb = np.column_stack([np.interp(f, xs, RAMP[:, c]) for c in range(3)])
    return rgb.astype(np.uint8)


def time_span(elapsed_s: float) -> float:
    """The time scale's span [s]: :data:`TIME_SPAN_MIN_S` doubled until it covers
    ``elapsed_s``."""
    if elapsed_s <= TIME_SPAN_MIN_S:
        return TIME_SPAN_MIN_S
    return TIME_SPAN_MIN_S * 2.0 ** math.ceil(math.log2(elapsed_s / TIME_SPAN_MIN_S))


def wall_distance(xy: np.ndarray, segments: np.ndarray, block: int = 65_536) -> np.ndarray:
    """Distance [m] from each point ``xy`` (N, 2) to the nearest of the ``segments``
    (W, 2, >=2: start, end), inf with no segment.

    For a segment a->b with d = b - a: s = clip((p - a).d / |d|^2, 0, 1), distance
    |p - (a + s d)|. Computed in blocks of ``block`` points (memory N x W per block).
    """
    n = len(xy)
    out = np.full(n, np.inf)
    if n == 0 or len(segments) == 0:
        return out
    a = segments[:, 0, :2].astype(float)
    d = segments[:, 1, :2].astype(float) - a
    dd = np.maximum((d * d).sum(axis=1), 1e-12)
    for i in range(0, n, block):
        p = np.asarray(xy[i : i + block], dtype=float)
        rel = p[:, None, :] - a[None, :, :]
        s = np.clip((rel * d[None]).sum(axis=2) / dd[None], 0.0, 1.0)
        diff = rel - s[:, :, None] * d[None]
        out[i : i + block] = np.sqrt((diff * diff).sum(axis=2)).min(axis=1)
    return out


@dataclass(frozen=True)
class MapStyle:
    """How points are drawn: the colour mode and its scales (see the module docstring),
    the point size [m]."""

    color_mode: str = "height"
    single_rgb: tuple[int, int, int] = (230, 230, 230)
    z_min: float = 0.0
    z_max: float = 2.8
    t0: float = 0.0
    time_span_s: float = TIME_SPAN_MIN_S
    range_max_m: float = 4.0
    wall_max_m: float = 0.5
    along_max_m: float = 0.3
    point_size: float = 0.02

    def colors(
        self,
        xyz: np.ndarray,
        t: np.ndarray,
        rng: np.ndarray,
        walls: np.ndarray,
        pose_std: PoseStdLog | None = None,
    ) -> np.ndarray:
        """Per-point colours (N, 3) uint8 for points ``xyz`` (N, 3) [m] measured at ``t``
        [s] with ranges ``rng`` [m]; ``walls`` (W, 2, >=2) the wall segments; ``pose_std``
        the estimate's standard deviations over time (``along-track σ``)."""
        mode = self.color_mode
        if mode == "along-track σ":
            along = np.full(len(t), np.nan) if pose_std is None else pose_std.along_at(t)
            out = ramp_colors(np.nan_to_num(along), 0.0, self.along_max_m)
            out[np.isnan(along)] = self.single_rgb
            return out
        if mode == "height":
            return ramp_colors(xyz[:, 2], self.z_min, self.z_max)
        if mode == "time":
            return ramp_colors(t, self.t0, self.t0 + self.time_span_s)
        if mode == "range":
            return ramp_colors(rng, 0.0, self.range_max_m)
        if mode == "wall distance":
            dist = np.minimum(wall_distance(xyz[:, :2], walls), self.wall_max_m)
            return ramp_colors(dist, 0.0, self.wall_max_m)
        if mode == "single":
            return np.tile(np.array(self.single_rgb, dtype=np.uint8), (len(xyz), 1))
        raise ValueError(f"unknown colour mode {mode!r}; choose one of {COLOR_MODES}")

    def legend(self) -> tuple[str, str, str]:
        """(quantity, low end, high end) of the scale, with units."""
        mode = self.color_mode
        if mode == "height":
            return "height z", f"{self.z_min:.1f} m", f"{self.z_max:.1f} m"
        if mode == "time":
            return "time since the first point", "0 s", f"{self.time_span_s:.0f} s"
        if mode == "range":
            return "laser range", "0 m", f"{self.range_max_m:.1f} m"
        if mode == "wall distance":
            return "distance to the nearest wall", "0 m", f"≥ {self.wall_max_m:.2f} m"
        if mode == "along-track σ":
            return "along-track s.d. (grey: no covariance)", "0 m", f"≥ {self.along_max_m:.2f} m"
        return "single colour", "", ""

    def colour_key(self) -> tuple:
        """What the current mode's colours depend on (a change re-colours every point
        sent; a scale another mode uses, e.g. the time span while colouring by height,
        does not)."""
        scales = {
            "height": (self.z_min, self.z_max),
            "time": (self.t0, self.time_span_s),
            "range": (self.range_max_m,),
            "wall distance": (self.wall_max_m,),
            "along-track σ": (self.along_max_m, self.single_rgb),
            "single": (self.single_rgb,),
        }
        return (self.color_mode, *scales.get(self.color_mode, ()))


def legend_image(width: int = 256, height: int = 16) -> np.ndarray:
    """The colour ramp as an RGB image (height, width, 3) uint8, low end on the left."""
    row = ramp_colors(np.linspace(0.0, 1.0, width), 0.0, 1.0)
    return np.repeat(row[None, :, :], height, axis=0)


@dataclass(frozen=True)
class Section:
    """Keep points with z_min <= z <= z_max and inside the clip box [m]."""

    z_min: float = -math.inf
    z_max: float = math.inf
    x_min: float = -math.inf
    x_max: float = math.inf
    y_min: float = -math.inf
    y_max: float = math.inf

    @property
    def everything(self) -> bool:
        """True when no bound is set."""
        return self == Section()

    def mask(self, xyz: np.ndarray) -> np.ndarray:
        """Boolean (N,): which of the points ``xyz`` (N, 3) are kept."""
        x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        return (
            (z >= self.z_min)
            & (z <= self.z_max)
            & (x >= self.x_min)
            & (x <= self.x_max)
            & (y >= self.y_min)
            & (y <= self.y_max)
        )
