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
  and max error [m]; unmatched detected corners are ``false_corners``, unmatched true
  corners ``missed_corners``. Pass only the true corners the route can see:
  :func:`visible_corners` picks them for a push-broom laser.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from server.core.landmarks.detection import Landmarks, undirected_angle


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
) -> dict[str, Any]:
    """Score detected landmarks; ``true_walls`` (W x 4: x0, y0, x1, y1) and ``true_corners``
    (C x 2) in the world frame [m]. Returns the six figures of the module docstring:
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
    pairs = []
    if len(det) and len(tc):
        dist = np.hypot(*(tc[:, None, :] - det[None, :, :]).transpose(2, 0, 1))
        ti, di = np.nonzero(dist <= corner_match_m)
        order = np.argsort(dist[ti, di], kind="stable")
        used_t, used_d = set(), set()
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
        "false_corners": len(det) - len(pairs),
        "missed_corners": len(tc) - len(pairs),
    }


def visible_corners(
    true_corners: np.ndarray,
    true_poses: np.ndarray,
    max_range_m: float = 4.0,
    plane_tol_m: float = 0.1,
) -> np.ndarray:
    """The true corners (C x 2) some scan of the route could see.

    The push-broom laser's scan plane is vertical through the robot's lateral axis, so in
    plan it is the line through (x, y) along (-sin theta, cos theta). A corner is visible
    when, for some true pose (N x 3), it lies within ``plane_tol_m`` of that line and within
    ``max_range_m`` of the robot. Occlusion is not modelled.
    """
    tc = np.asarray(true_corners, dtype=float).reshape(-1, 2)
    poses = np.asarray(true_poses, dtype=float).reshape(-1, 3)
    if len(tc) == 0 or len(poses) == 0:
        return tc[:0]
    d = tc[:, None, :] - poses[None, :, :2]  # (C, N, 2)
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    along = d[..., 0] * c + d[..., 1] * s  # distance from the scan plane
    seen = (np.abs(along) <= plane_tol_m) & (np.hypot(d[..., 0], d[..., 1]) <= max_range_m)
    return tc[seen.any(axis=1)]
