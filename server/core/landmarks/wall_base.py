"""Wall-base points: the input of landmark detection, picked from each projected scan.

The push-broom laser's scan plane is vertical and across the direction of travel, so each
scan is one cross section: a wall on the left, the ceiling, a wall on the right. The
near-horizontal beams on each side hit the walls low down ("wall base"); their horizontal
positions, one per side per scan, traced in acquisition order, draw the walls in plan.
The near-vertical beams hit the ceiling.

Reduction to one point per side per scan: among the side's valid beams (finite range in
the laser's window) with a positive range, an elevation in the band [min, max] and a point
at least ``floor_clearance_m`` above the floor (robot frame z = 0), the wall-base point is
the component-wise median of their points (x, y, z) and its range the median of their
ranges.
On a vertical wall all in-band beams share one horizontal position, so the median is that
position; a single stray beam (a chair leg, a dropout) cannot move it. The floor is why
the clearance: a beam at elevation e < 0 from the laser's height z_l meets the floor at
the horizontal distance z_l / tan(-e) (2.3 m for 0.4 m and -10 deg), so wherever the side's
wall is farther than that (a wide corridor, or the scan plane swept along a corridor while
the robot turns) the band's lower beams hit the floor short of the wall, and a median
over floor and wall points lies on neither. The ceiling sample of
a scan is the median z of the valid beams at or above the ceiling elevation.

:class:`WallBaseSequences` keeps the samples in chunked numpy arrays (no Python object per
point), so a whole map's sequences are handed to :func:`server.core.landmarks.detection.detect` as
arrays.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from server.core.mapping.mapstore import PosesAt
from server.core.mapping.projection import LEFT, RIGHT, RobotFrameScan

__all__ = [
    "LEFT",
    "RIGHT",
    "WallBaseError",
    "WallBaseSample",
    "WallBaseSequences",
    "scan_wall_base",
]


class WallBaseError(ValueError):
    """Raised for malformed input (poses, rows, side codes, band)."""


def column_median(a: np.ndarray) -> np.ndarray:
    """The median of each column of a non-empty (n, k) array: np.median's result, without
    its overhead (which dominates for the few dozen beams of a band)."""
    s = a.copy(order="K")  # np.sort's copy and sort, without its Python wrapper
    s.sort(axis=0)
    n = s.shape[0]
    return s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])


@dataclass(frozen=True)
class WallBaseSample:
    """One scan's wall-base points in the robot frame and its ceiling sample.

    ``points`` (k x 3) [m], ``ranges_m`` (k,), ``sides`` (k,) 1 left / -1 right, ``times``
    (k,) [s] the median time of each point's beams (the robot pose to use is the one at
    that time), k <= 2; ``ceiling_z`` [m] above the robot frame's origin, or None.
    """

    points: np.ndarray
    ranges_m: np.ndarray
    sides: np.ndarray
    times: np.ndarray
    ceiling_z: float | None


def scan_wall_base(
    scan: RobotFrameScan,
    band_deg: tuple[float, float],
    ceiling_min_elevation_deg: float,
    floor_clearance_m: float,
) -> WallBaseSample:
    """A scan's wall-base points (robot frame) and ceiling sample, as the module docstring
    reduces them.

    ``scan`` holds the valid beams in the robot frame with their sides and elevations
    (:func:`server.core.mapping.projection.scan_in_robot_frame`); ``band_deg`` is the wall-base
    elevation band (min, max) [deg], ``ceiling_min_elevation_deg`` the ceiling limit [deg],
    ``floor_clearance_m`` the height [m] below which a band beam's point is a floor return.
    Each point also gets a time: the median time of its beams.
    """
    lo, hi = band_deg
    if not lo < hi:
        raise WallBaseError(f"elevation band must have min < max, got {band_deg}")
    elev, ranges = scan.elevations, scan.ranges_m
    returned = ranges > 0.0
    in_band = returned & (elev >= math.radians(lo)) & (elev <= math.radians(hi))
    z = scan.columns[2]
    in_band &= z >= floor_clearance_m
    meds = np.empty((2, 5))  # per side found: x, y, z, range, time
    codes = []
    for code in (LEFT, RIGHT):
        idx = (in_band & (scan.sides == code)).nonzero()[0]
        if idx.size:
            # one median over the columns x, y, z, range, time
            meds[len(codes)] = column_median(scan.columns.take(idx, axis=1).T)
            codes.append(code)
    meds = meds[: len(codes)]
    up = returned & (elev >= math.radians(ceiling_min_elevation_deg))
    ceiling = z[up]
    return WallBaseSample(
        points=meds[:, :3],
        ranges_m=meds[:, 3],
        sides=np.array(codes, dtype=int),
        times=meds[:, 4],
        ceiling_z=float(column_median(ceiling[:, None])[0]) if ceiling.size else None,
    )


class _Column:
    """A growable table of float rows stored in fixed-size numpy chunks."""

    def __init__(self, width: int, chunk_rows: int) -> None:
        self._width = width
        self._chunk_rows = chunk_rows
        self._chunks: list[np.ndarray] = []
        self._n = 0
        self._cache: np.ndarray | None = None

    def __len__(self) -> int:
        return self._n

    def append(self, row: Sequence[float]) -> None:
        k = self._n % self._chunk_rows
        if k == 0:
            self._chunks.append(np.empty((self._chunk_rows, self._width)))
        self._chunks[-1][k] = row
        self._n += 1
        self._cache = None

    def extend(self, rows: np.ndarray) -> None:
        done = 0
        while done < len(rows):
            k = self._n % self._chunk_rows
            if k == 0:
                self._chunks.append(np.empty((self._chunk_rows, self._width)))
            take = min(self._chunk_rows - k, len(rows) - done)
            self._chunks[-1][k : k + take] = rows[done : done + take]
            self._n += take
            done += take
        self._cache = None

    def frozen(self) -> _Column:
        """A copy unaffected by later appends (it shares the cached concatenation, which
        appends never write to)."""
        arr = self.array()
        copy = _Column(self._width, max(len(arr), 1))
        copy._chunks, copy._n, copy._cache = [arr], len(arr), arr
        return copy

    def array(self) -> np.ndarray:
        """All rows as one (n, width) array (cached until the next append; do not modify)."""
        if self._cache is None:
            if not self._chunks:
                self._cache = np.empty((0, self._width))
            else:
                self._cache = np.concatenate(self._chunks)[: self._n]
        return self._cache

    def clear(self) -> None:
        self._chunks.clear()
        self._n = 0
        self._cache = None


class WallBaseSequences:
    """The left and right wall-base sequences and the ceiling samples of a whole map.

    Rows are ``[x, y, z, range_m, scan_index, t]`` in acquisition order (world frame [m],
    range [m], the scan's running index, the point's time [s]: the time whose pose placed
    it, :attr:`WallBaseSample.times`); ceiling rows are ``[z, scan_index, t]`` (t the
    scan's time stamp). Storage grows in chunks of ``chunk_rows`` rows.
    """

    def __init__(self, chunk_rows: int = 4096) -> None:
        if chunk_rows < 1:
            raise WallBaseError("chunk_rows must be >= 1")
        self._sides = {LEFT: _Column(6, chunk_rows), RIGHT: _Column(6, chunk_rows)}
        self._ceiling = _Column(3, chunk_rows)
        self.n_scans = 0

    def append_sample(self, t: float, sample: WallBaseSample, poses: np.ndarray) -> None:
        """Append one scan's robot-frame sample, taken to the world with ``poses``: one pose
        (x, y, theta) [m, m, rad] for the scan, or one per point (k x 3, e.g. the trajectory
        at ``sample.times``). The ceiling sample is a height and is stored as is."""
        poses = np.asarray(poses, dtype=float)
        if poses.ndim == 1:
            poses = np.broadcast_to(poses, (len(sample.sides), 3))
        if poses.shape != (len(sample.sides), 3):
            raise WallBaseError(f"need one pose or {len(sample.sides)} poses, got {poses.shape}")
        for p, r, code, ti, (x, y, th) in zip(
            sample.points.tolist(),
            sample.ranges_m.tolist(),
            sample.sides.tolist(),
            sample.times.tolist(),
            poses.tolist(),
            strict=True,
        ):
            c, s = math.cos(th), math.sin(th)
            w = (x + c * p[0] - s * p[1], y + s * p[0] + c * p[1], p[2])
            self._sides[code].append([*w, r, self.n_scans, ti])
        if sample.ceiling_z is not None:
            self._ceiling.append([sample.ceiling_z, self.n_scans, t])
        self.n_scans += 1

    def append_points(self, code: int, rows: np.ndarray) -> None:
        """Append already reduced rows ``[x, y, z, range_m, scan_index, t]`` (k x 6) to a side."""
        if code not in self._sides:
            raise WallBaseError(f"side code must be {LEFT} or {RIGHT}, got {code}")
        rows = np.atleast_2d(np.asarray(rows, dtype=float))
        if rows.shape[1] != 6:
            raise WallBaseError(f"rows must be k x 6, got shape {rows.shape}")
        if not np.isfinite(rows).all():
            raise WallBaseError("rows must be finite")
        self._sides[code].extend(rows)

    def side(self, code: int) -> np.ndarray:
        """The (n, 6) rows of one side (LEFT or RIGHT), acquisition order."""
        if code not in self._sides:
            raise WallBaseError(f"side code must be {LEFT} or {RIGHT}, got {code}")
        return self._sides[code].array()

    def ceiling(self) -> np.ndarray:
        """The (n, 3) ceiling rows ``[z, scan_index, t]``."""
        return self._ceiling.array()

    def __len__(self) -> int:
        return len(self._sides[LEFT]) + len(self._sides[RIGHT])

    def replaced(self, placed_at: PosesAt, poses_at: PosesAt) -> WallBaseSequences:
        """A copy with every wall-base point moved from the pose that placed it to another
        trajectory's pose at the point's time t (both (N, 3) x, y, theta [m, rad] in the
        world frame from ``placed_at(t)`` and ``poses_at(t)``)::

            w' = p'(t) + R(theta'(t) - theta(t)) (w - p(t))

        which is the robot-frame point placed again with the new pose. z, range, scan index,
        time and the ceiling samples are kept."""
        out = WallBaseSequences()
        for code, col in self._sides.items():
            rows = col.array().copy()
            if len(rows):
                t = rows[:, 5]
                old, new = placed_at(t), poses_at(t)
                d = new[:, 2] - old[:, 2]
                c, s = np.cos(d), np.sin(d)
                rx, ry = rows[:, 0] - old[:, 0], rows[:, 1] - old[:, 1]
                rows[:, 0] = new[:, 0] + c * rx - s * ry
                rows[:, 1] = new[:, 1] + s * rx + c * ry
                out._sides[code].extend(rows)
        out._ceiling = self._ceiling.frozen()
        out.n_scans = self.n_scans
        return out

    def snapshot(self) -> WallBaseSequences:
        """The sequences as they are now, unaffected by later appends (one concatenation per
        column, cached by the column): for a detection outside the pipeline's lock."""
        snap = WallBaseSequences()
        snap._sides = {code: col.frozen() for code, col in self._sides.items()}
        snap._ceiling = self._ceiling.frozen()
        snap.n_scans = self.n_scans
        return snap

    def clear(self) -> None:
        """Forget every sample (a new map)."""
        for col in self._sides.values():
            col.clear()
        self._ceiling.clear()
        self.n_scans = 0
