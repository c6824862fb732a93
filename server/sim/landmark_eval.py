"""Landmark accuracy against a world's true walls and corners (2-D, world frame, metres).

Matching rules:

- **Walls.** Each detected wall is matched to the true wall segment that is within
  ``wall_match_angle_deg`` of its direction and nearest to its midpoint (point-to-segment
  distance, at most ``wall_match_distance_m``). For a matched wall the angle error is the
  undirected angle between the two lines [deg], the offset error the larger orthogonal
  distance of the detected wall's two end points from the true wall's line [m]. Detected
  walls with no match do not enter the wall errors (a short or spurious wall is caught by
  the corner counts). The reported figures are the maxima over matched walls (None when
  nothing matched).
- **Corners.** One-to-one: all (true, detected) pairs closer than ``corner_match_m`` are
  taken in ascending distance, each corner used at most once. Matched pairs give the mean
  and max error [m]; unmatched detected corners are ``false_corners`` (but for those within
  ``corner_match_m`` of a true corner that is not scored, ``unscored_corners``: a real
  corner found where the route gives no claim to one is not false), unmatched true
  corners ``missed_corners``. Pass only the true corners the route can see:
  :func:`visible_corners` picks them for a push-broom laser.

Which true corners the route can see (the denominator of "corners missed"): a corner counts
as *passed* when both

1. the scan plane passes it: some true pose has it within ``plane_tol_m`` (0.1 m) of the
   scan plane and within the laser window's ``max_range_m`` (4 m), and
2. the laser traces both of its walls near it (:func:`traced_corners`): of the
   :func:`true_wall_base` points (the wall-base reduction of the pipeline, one point per
   side per scan, made from the beams' TRUE hit points, so with perfect poses), at least
   ``TRACE_MIN_POINTS`` lie on each of two walls meeting there at >= ``TRACE_MIN_ANGLE_DEG``,
   spanning >= ``TRACE_MIN_WALL_M`` along the wall without a step wider than
   ``TRACE_MAX_GAP_M``, the nearest within ``TRACE_GATE_M`` of the corner.

The second condition is what takes out the corners no wall-base line can give: a T
junction's corner the robot only passes across (the spur's side walls run parallel to the
scan plane, and the band beams never hit them), a corner next to a glass gap (glass
returns nothing: the true walls are cut there, so the wall piece left at the corner is too
short or unseen), a wall hidden near the corner behind a cabinet (the band's median lies on
the cabinet, not on the wall), and a wall farther than the laser window. The thresholds are
fixed constants, not the detector's parameters (a detector tuned to need more cannot excuse
its own misses): the defaults of ``min_points``, ``min_length_m``, ``corner_gate_m`` and
``corner_angle_min_deg``, and ``TRACE_MAX_GAP_M``, which the detector has no counterpart of.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from server.core.landmarks.detection import Landmarks, undirected_angle
from server.core.mapping.projection import LEFT, RIGHT

#: A true corner's wall counts as traced with this many true wall-base points on it [points],
TRACE_MIN_POINTS = 10
#: spanning this far along it [m],
TRACE_MIN_WALL_M = 1.0
#: the nearest this close to the corner [m],
TRACE_GATE_M = 0.8
#: with no step between neighbours along the wall wider than this [m] (a cabinet, >= 0.8 m
#: wide, in front of the wall interrupts it; a pillar, <= 0.45 m, and the footprints of a
#: turning scan plane at up to 3 m range do not);
TRACE_MAX_GAP_M = 0.5
#: the corner's two traced walls meet at least this steeply [deg].
TRACE_MIN_ANGLE_DEG = 30.0
#: A wall-base point lies on a true wall when within this distance of its segment [m];
TRACE_ON_WALL_M = 0.03
#: a true wall belongs to a corner when its segment passes within this distance of it [m].
TRACE_TOUCH_M = 0.05


class LandmarkEvalError(ValueError):
    """Raised for malformed true walls or corners."""


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    den = float(ab @ ab)
    s = 0.0 if den == 0.0 else min(max(float((p - a) @ ab) / den, 0.0), 1.0)
    return float(np.hypot(*(p - (a + s * ab))))


def evaluate_landmarks(
    landmarks: Landmarks,
    true_walls: np.ndarray,
    true_corners: np.ndarray,
    wall_match_angle_deg: float = 15.0,
    wall_match_distance_m: float = 0.5,
    corner_match_m: float = 0.5,
    unscored_corners: np.ndarray | None = None,
) -> dict[str, Any]:
    """Score detected landmarks; ``true_walls`` (W x 4: x0, y0, x1, y1), ``true_corners``
    (C x 2) and ``unscored_corners`` (U x 2, default none: the world's other true corners)
    in the world frame [m]. Returns the six figures of the module docstring:
    ``wall_angle_error_deg_max``, ``wall_offset_error_m_max``, ``corner_error_mean_m``,
    ``corner_error_max_m`` (None when nothing matched), ``false_corners``, ``missed_corners``.
    """
    tw = np.asarray(true_walls, dtype=float).reshape(-1, 4)
    tc = np.asarray(true_corners, dtype=float).reshape(-1, 2)
    if not (np.isfinite(tw).all() and np.isfinite(tc).all()):
        raise LandmarkEvalError("true walls and corners must be finite")
    angle_errs, offset_errs = [], []
    for wall in landmarks.walls:
        f = wall.line
        mid = 0.5 * (f.start + f.end)
        best: tuple[float, float, float] | None = None
        for x0, y0, x1, y1 in tw:
            a, b = np.array([x0, y0]), np.array([x1, y1])
            d = b - a
            length = math.hypot(d[0], d[1])
            if length == 0.0:
                raise LandmarkEvalError("a true wall has zero length")
            ang = math.degrees(undirected_angle(f.alpha, math.atan2(d[1], d[0]) + math.pi / 2))
            dist = _point_segment_distance(mid, a, b)
            if ang > wall_match_angle_deg or dist > wall_match_distance_m:
                continue
            if best is None or dist < best[0]:
                nrm = np.array([-d[1], d[0]]) / length
                off = max(abs(float((e - a) @ nrm)) for e in (f.start, f.end))
                best = (dist, ang, off)
        if best is not None:
            angle_errs.append(best[1])
            offset_errs.append(best[2])
    det = np.array([c.xy for c in landmarks.corners]).reshape(-1, 2)
    pairs: list[float] = []
    used_d: set[int] = set()
    if len(det) and len(tc):
        dist = np.hypot(*(tc[:, None, :] - det[None, :, :]).transpose(2, 0, 1))
        ti, di = np.nonzero(dist <= corner_match_m)
        order = np.argsort(dist[ti, di], kind="stable")
        used_t: set[int] = set()
        for k in order:
            t, d = int(ti[k]), int(di[k])
            if t not in used_t and d not in used_d:
                used_t.add(t)
                used_d.add(d)
                pairs.append(float(dist[t, d]))
    return {
        "wall_angle_error_deg_max": max(angle_errs) if angle_errs else None,
        "wall_offset_error_m_max": max(offset_errs) if offset_errs else None,
        "corner_error_mean_m": float(np.mean(pairs)) if pairs else None,
        "corner_error_max_m": max(pairs) if pairs else None,
        "false_corners": len(det)
        - len(pairs)
        - _near_unscored(det, used_d, unscored_corners, corner_match_m),
        "missed_corners": len(tc) - len(pairs),
    }


def _near_unscored(
    det: np.ndarray, used: set[int], unscored: np.ndarray | None, match_m: float
) -> int:
    """How many detected corners not in ``used`` lie within ``match_m`` of an unscored one."""
    if unscored is None or not len(det):
        return 0
    u = np.asarray(unscored, dtype=float).reshape(-1, 2)
    free = [k for k in range(len(det)) if k not in used]
    if not len(u) or not free:
        return 0
    dist = np.hypot(*(det[free][:, None, :] - u[None, :, :]).transpose(2, 0, 1))
    return int((dist.min(axis=1) <= match_m).sum())


def visible_corners(
    true_corners: np.ndarray,
    true_poses: np.ndarray,
    max_range_m: float = 4.0,
    plane_tol_m: float = 0.1,
    mask: bool = False,
) -> np.ndarray:
    """The true corners (C x 2) some scan of the route could see (with ``mask``, the (C,)
    boolean mask of them instead).

    The push-broom laser's scan plane is vertical through the robot's lateral axis, so in
    plan it is the line through (x, y) along (-sin theta, cos theta). A corner is visible
    when, for some true pose (N x 3), it lies within ``plane_tol_m`` of that line and within
    ``max_range_m`` of the robot. Occlusion is not modelled.
    """
    tc = np.asarray(true_corners, dtype=float).reshape(-1, 2)
    poses = np.asarray(true_poses, dtype=float).reshape(-1, 3)
    if len(tc) == 0 or len(poses) == 0:
        return np.zeros(len(tc), dtype=bool) if mask else tc[:0]
    d = tc[:, None, :] - poses[None, :, :2]  # (C, N, 2)
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    along = d[..., 0] * c + d[..., 1] * s  # distance from the scan plane
    seen = (np.abs(along) <= plane_tol_m) & (np.hypot(d[..., 0], d[..., 1]) <= max_range_m)
    return seen.any(axis=1) if mask else tc[seen.any(axis=1)]


def _row_median(a: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Per row (axis 1) component-wise median of ``a`` (S, B, k) over the entries where
    ``ok`` (S, B); NaN for a row with none."""
    v = np.where(ok[..., None], a, np.nan)
    s = np.sort(v, axis=1)  # NaN sort last
    k = ok.sum(axis=1)
    lo = np.clip((k - 1) // 2, 0, None)
    hi = np.clip(k // 2, 0, a.shape[1] - 1)
    rows = np.arange(a.shape[0])
    med = 0.5 * (s[rows, lo] + s[rows, hi])
    med[k == 0] = np.nan
    return med


def band_beams(
    elevations: np.ndarray, sides: np.ndarray, band_deg: tuple[float, float]
) -> np.ndarray:
    """Indices of the beams looking to a side with an elevation [rad] in ``band_deg`` [deg]."""
    elev = np.asarray(elevations, dtype=float)
    band = (elev >= math.radians(band_deg[0])) & (elev <= math.radians(band_deg[1]))
    return np.flatnonzero(band & (np.asarray(sides) != 0))


def true_wall_base(
    hit_points: np.ndarray,
    true_range_m: np.ndarray,
    elevations: np.ndarray,
    sides: np.ndarray,
    band_deg: tuple[float, float] = (-10.0, 10.0),
    max_range_m: float = 4.0,
    floor_clearance_m: float = 0.05,
) -> np.ndarray:
    """The wall-base points (M x 2, world frame [m]) a perfect pose would give: per scan and
    side, the component-wise median of the TRUE hit points of the beams in the wall-base
    band (as :func:`server.core.landmarks.wall_base.scan_wall_base` reduces a scan).

    ``hit_points`` (S, B, 3) [m] world frame (NaN for no echo) and ``true_range_m`` (S, B)
    [m] per scan and beam; ``elevations`` (B,) [rad] and ``sides`` (B,) the beams' elevation
    and side under the assumed mount (:class:`server.core.mapping.projection.BeamGeometry`);
    a beam counts when its elevation is in ``band_deg`` [deg], its range finite and at most
    ``max_range_m`` [m] (the laser window), and its hit at least ``floor_clearance_m`` [m]
    above the floor (world z).
    """
    hp = np.asarray(hit_points, dtype=float)
    r = np.asarray(true_range_m, dtype=float)
    band = np.zeros(len(elevations), dtype=bool)
    band[band_beams(elevations, sides, band_deg)] = True
    out = []
    for code in (LEFT, RIGHT):
        cols = np.flatnonzero(band & (np.asarray(sides) == code))
        if cols.size == 0 or hp.shape[0] == 0:
            continue
        h, rr = hp[:, cols, :2], r[:, cols]
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(rr) & (rr <= max_range_m) & (hp[:, cols, 2] >= floor_clearance_m)
        med = _row_median(h, ok)
        out.append(med[np.isfinite(med[:, 0])])
    return np.concatenate(out) if out else np.zeros((0, 2))


def traced_corners(
    true_corners: np.ndarray, true_walls: np.ndarray, wall_base_xy: np.ndarray
) -> np.ndarray:
    """Which true corners (C x 2) have both walls traced by the wall-base points
    ``wall_base_xy`` (M x 2, :func:`true_wall_base`): a (C,) bool mask, by the rule of the
    module docstring (condition 2). ``true_walls`` (W x 4: x0, y0, x1, y1), world frame [m].

    For a true wall through the corner with unit direction u, its points are those within
    ``TRACE_ON_WALL_M`` of the segment; s_i = |(p_i - c) . u| is each one's distance from
    the corner c along the wall. The traced piece nearest the corner is the run of sorted
    s from the smallest up to the first step > ``TRACE_MAX_GAP_M`` (a cabinet in front of
    the wall ends it, a turning scan plane's sparse footprints and a pillar do not). The
    wall is traced when that piece has >= TRACE_MIN_POINTS points, starts within
    TRACE_GATE_M of the corner and spans >= TRACE_MIN_WALL_M.
    """
    tc = np.asarray(true_corners, dtype=float).reshape(-1, 2)
    tw = np.asarray(true_walls, dtype=float).reshape(-1, 4)
    pts = np.asarray(wall_base_xy, dtype=float).reshape(-1, 2)
    a, b = tw[:, :2], tw[:, 2:]
    length = np.hypot(*(b - a).T)
    if np.any(length == 0.0):
        raise LandmarkEvalError("a true wall has zero length")
    u = (b - a) / length[:, None]
    nrm = np.column_stack([-u[:, 1], u[:, 0]])
    traced = np.zeros(len(tw), dtype=bool)
    on_wall = []
    for k in range(len(tw)):
        d = pts - a[k]
        t = d @ u[k]
        on = (np.abs(d @ nrm[k]) <= TRACE_ON_WALL_M) & (t >= 0.0) & (t <= length[k])
        on_wall.append(t[on])
        traced[k] = on.sum() >= TRACE_MIN_POINTS
    out = np.zeros(len(tc), dtype=bool)
    min_angle = math.radians(TRACE_MIN_ANGLE_DEG)
    for i, c in enumerate(tc):
        dirs = []
        for k in np.flatnonzero(traced):
            if _point_segment_distance(c, a[k], b[k]) > TRACE_TOUCH_M:
                continue
            s = np.sort(np.abs(on_wall[k] - float((c - a[k]) @ u[k])))
            breaks = np.flatnonzero(np.diff(s) > TRACE_MAX_GAP_M)
            run = s[: breaks[0] + 1] if breaks.size else s
            if (
                run[0] <= TRACE_GATE_M
                and run[-1] - run[0] >= TRACE_MIN_WALL_M
                and len(run) >= TRACE_MIN_POINTS
            ):
                dirs.append(math.atan2(u[k, 1], u[k, 0]))
        out[i] = any(
            undirected_angle(p, q) >= min_angle for j, p in enumerate(dirs) for q in dirs[j + 1 :]
        )
    return out
