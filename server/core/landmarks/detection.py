"""Landmarks ("marcas"): walls, corners and the ceiling height, detected from a whole map.

Block diagram of :func:`detect` (pure numpy, no I/O, world frame, metres):

1. **extract** — each side's wall-base sequence
(:class:`server.core.landmarks.wall_base.WallBaseSequences`)
   is cut into lines by the selected extractor (:mod:`server.core.landmarks.line_fit`: the thesis's
   incremental fitting with range-scaled gates, or split-and-merge);
2. **fit** — each line's inliers get a total-least-squares fit with covariance; lines with
   fewer than ``min_points`` inliers or shorter than ``min_length_m`` are dropped (this is
   what rejects a door leaf standing open off a wall: a short oblique segment); the runs
   of points no line took are extracted again with the wider gate ``k_pp_sweep`` (a wall
   only a turning scan plane swept, its footprints about as far apart as ``k_pp`` r); each kept
   line then grows over the points on it beyond its ends, up to ``grow_gap_m`` apart along
   it (the sparse footprints a turning scan plane leaves towards a corner), or up to
   ``grow_occluded_m`` across a gap where nothing contradicts the wall (a cabinet in front
   of it, a window that returns nothing), and is fitted again; a line of enough points but
   too short grows the same way and is kept if it grows long enough (a wall seen in
   pieces between cabinets);
3. **merge** — collinear, overlapping walls (the same wall seen on both passes, or from
   both sides) are re-fitted as one;
4. **corners** — every pair of walls of at least ``corner_min_points`` inliers each,
   meeting at >= ``corner_angle_min_deg``, is intersected (Cramer's rule on the two Hessian
   normal forms); the corner is kept only when an end point of each wall lies within
   ``corner_gate_m`` of it and the end point of one of them within ``corner_reach_m``
   (a cabinet face that stops short of the wall beside it, both lines extrapolated to where
   no wall meets another, makes none); its covariance is propagated
   from both walls' fits; of corners closer than ``corner_merge_m`` only the best
   determined is kept;
5. **ceiling** — the median of the per-scan ceiling samples, with 1.4826 x MAD as spread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from server.core.landmarks.line_fit import (
    LineFit,
    fit_line,
    incremental_segments,
    split_merge_segments,
)
from server.core.landmarks.wall_base import LEFT, RIGHT, WallBaseSequences
from server.core.params import LandmarkParams


@dataclass(frozen=True)
class Wall:
    """A detected wall: its line fit (world frame) and the side(s) that saw it."""

    line: LineFit
    sides: tuple[str, ...]


@dataclass(frozen=True)
class Corner:
    """A corner: where walls ``walls[0]`` and ``walls[1]`` (indices into walls) meet.

    ``xy`` [m] world frame; ``cov`` its 2x2 covariance [m^2]; ``angle_deg`` the angle
    between the walls, in [corner_angle_min_deg, 90].
    """

    xy: np.ndarray
    cov: np.ndarray
    walls: tuple[int, int]
    angle_deg: float


@dataclass(frozen=True)
class Ceiling:
    """The ceiling height [m] (median of per-scan samples), spread 1.4826 MAD [m], count."""

    height_m: float
    spread_m: float
    n_scans: int


@dataclass(frozen=True)
class Landmarks:
    """Everything :func:`detect` finds; ``ceiling`` is None without ceiling samples."""

    walls: list[Wall]
    corners: list[Corner]
    ceiling: Ceiling | None


@dataclass
class _Candidate:
    """A wall during detection: its fit, its inlier points and the sides that saw it."""

    fit: LineFit
    xy: np.ndarray
    sides: tuple[str, ...]


#: A growing wall walks past at most this many points in a row in front of it (see
#: :func:`_grow`).
GROW_HIDDEN_MAX = 100
#: Furniture and pillars stand at most this far proud of a wall, a door's recess is
#: shallower; an opening into a room or a corridor is deeper [m] (see :func:`_grow`).
OCCLUDER_DEPTH_M = 0.8
#: A crossed gap counts only when at least this many points join beyond it (the edge of a
#: door leaves a stray point or two on the wall's line), and not when this many beyond it
#: belong to another wall on the same line (the wall goes on past a door) (see :func:`_grow`).
CROSS_MIN_POINTS = 5


def _grow(
    idx: np.ndarray,
    fit: LineFit,
    xy: np.ndarray,
    ranges_m: np.ndarray,
    used: np.ndarray,
    params: LandmarkParams,
) -> np.ndarray:
    """Step 2b: extend a line over the sequence's points beyond its first and last inlier
    that lie on it, without the point-to-point gate.

    Walking away from the line's ends (both ways in acquisition order), point j joins when
    no other line has it, |p_j . n - rho| <= k_pl r_j, and its position along the line
    t_j = p_j . u lies at most ``grow_gap_m`` beyond the span so far. A point off the line
    but that near the span (something standing in front of the wall: a pillar, a person)
    neither joins nor counts as a failure, up to ``GROW_HIDDEN_MAX`` of them in a row; any
    other point is a failure, and ``failure_limit`` consecutive failures stop the walk.

    A turning scan plane needs it: it sweeps a wall with footprints about r^2 / d * dpsi
    apart (range r, the wall's distance d, heading step dpsi per scan), wider than the
    point-to-point gate k_pp r wherever r > k_pp d / dpsi, so the gate alone ends the line
    well before the corner the sweep reaches.

    A gap may also be crossed: while every point since the last one that joined stood in
    front of the wall (off the line by at most ``OCCLUDER_DEPTH_M`` and nearer the laser
    than that last point: a cabinet; none at all where a window returned nothing), a point
    on the line up to ``grow_occluded_m`` beyond the span joins too. This reaches the
    piece of an end wall a turn sweeps between the corner and a cabinet, and the pieces of
    a wall seen between cabinets, too short to be walls of their own. A point farther off
    the line or farther from the laser (seen through an opening, or the wall behind a
    cabinet whose front is growing) ends that chance until the next point joins. A
    crossing is undone when fewer than ``CROSS_MIN_POINTS`` points join beyond it, or when
    that many on the line beyond it are another wall's (a door between two pieces of one
    wall).
    """
    (ux, uy), (nx, ny) = fit.direction, fit.normal
    lo = hi = float(xy[idx[0]] @ fit.direction)
    for k in idx.tolist():
        t = float(xy[k, 0] * ux + xy[k, 1] * uy)
        lo, hi = min(lo, t), max(hi, t)
    members = idx.tolist()
    for j0, step in ((int(idx.max()) + 1, 1), (int(idx.min()) - 1, -1)):
        j, fails, hidden, occluded = j0, 0, 0, True
        crossed: tuple[float, float, int] | None = None  # lo, hi, members before a gap
        taken = 0  # points on the line beyond the gap that another wall has
        r_last = float(ranges_m[j0 - step])  # the range of the last point that joined
        while 0 <= j < len(xy) and fails < params.failure_limit:
            x, y = float(xy[j, 0]), float(xy[j, 1])
            t = x * ux + y * uy
            off = abs(x * nx + y * ny - fit.rho)
            on_line = off <= params.k_pl * float(ranges_m[j])
            beyond = max(lo - t, t - hi)
            near = beyond <= params.grow_gap_m
            within = occluded and beyond <= params.grow_occluded_m
            if not used[j] and on_line and (near or within):
                if not near and crossed is None:
                    crossed = (lo, hi, len(members))
                members.append(j)
                lo, hi = min(lo, t), max(hi, t)
                fails, hidden, occluded, r_last = 0, 0, True, float(ranges_m[j])
            else:
                taken += crossed is not None and used[j] and on_line
                if taken >= CROSS_MIN_POINTS:
                    break
                occluded = (
                    within
                    and not on_line
                    and off <= OCCLUDER_DEPTH_M
                    and float(ranges_m[j]) < r_last
                )
                if not ((near or occluded) and (hidden := hidden + 1) <= GROW_HIDDEN_MAX):
                    fails += 1
            j += step
        if crossed is not None and (
            taken >= CROSS_MIN_POINTS or len(members) - crossed[2] < CROSS_MIN_POINTS
        ):
            lo, hi = crossed[0], crossed[1]
            del members[crossed[2] :]
    return np.array(sorted(members), dtype=np.intp)


def _segments(
    xy: np.ndarray, ranges_m: np.ndarray, params: LandmarkParams, k_pp: float
) -> list[np.ndarray]:
    """The selected extractor's inlier index arrays over one sequence, gate factor k_pp."""
    if params.extractor == "incremental":
        return incremental_segments(xy, ranges_m, k_pp, params.k_pl, params.failure_limit)
    return split_merge_segments(xy, ranges_m, k_pp, params.k_pl)


def _extract(
    xy: np.ndarray, ranges_m: np.ndarray, params: LandmarkParams, side: str
) -> list[_Candidate]:
    """Steps 1-2 for one sequence: extract lines, keep the long enough ones, extract again
    over each run of points no line took with the sweep gate ``k_pp_sweep``, grow each
    kept line over the points on it beyond its ends (:func:`_grow`) and fit it; then grow
    the lines of enough points but too short the same way, and keep those that grow long
    enough (a wall seen in short pieces between cabinets and pillars in front of it)."""
    used = np.zeros(len(xy), dtype=bool)
    kept: list[tuple[np.ndarray, LineFit]] = []
    short: list[tuple[np.ndarray, LineFit]] = []

    def keep(segments: list[np.ndarray], offset: int) -> None:
        for seg in segments:
            idx = seg + offset
            if len(idx) < params.min_points:
                continue
            fit = fit_line(xy[idx], params.point_sigma_m)
            if fit.length_m >= params.min_length_m:
                kept.append((idx, fit))
                used[idx] = True
            else:
                short.append((idx, fit))

    keep(_segments(xy, ranges_m, params, params.k_pp), 0)
    if params.k_pp_sweep > params.k_pp:
        free = np.flatnonzero(~used)
        for run in np.split(free, np.flatnonzero(np.diff(free) > 1) + 1) if free.size else []:
            if len(run) >= params.min_points:
                a, b = int(run[0]), int(run[-1]) + 1
                keep(_segments(xy[a:b], ranges_m[a:b], params, params.k_pp_sweep), a)
    out = []
    for idx, fit in kept:
        if params.grow_gap_m > 0.0:
            grown = _grow(idx, fit, xy, ranges_m, used, params)
            if len(grown) > len(idx):
                used[grown] = True
                idx, fit = grown, fit_line(xy[grown], params.point_sigma_m)
        out.append(_Candidate(fit, xy[idx], (side,)))
    for idx, fit in short if params.grow_gap_m > 0.0 else []:
        if used[idx].any():
            continue
        grown = _grow(idx, fit, xy, ranges_m, used, params)
        fit = fit_line(xy[grown], params.point_sigma_m)
        if fit.length_m >= params.min_length_m:
            used[grown] = True
            out.append(_Candidate(fit, xy[grown], (side,)))
    return out


def undirected_angle(a1: float, a2: float) -> float:
    """Angle between two lines of normal angles a1, a2 [rad], in [0, pi/2]."""
    d = abs(a1 - a2) % math.pi
    return min(d, math.pi - d)


def _mergeable(a: LineFit, b: LineFit, params: LandmarkParams) -> bool:
    """Collinear within the merge tolerances, and overlapping or within merge_gap_m.

    The shorter wall's end points must lie within merge_offset_m of the longer wall's line
    (the longer line is the better-determined one; extrapolating a short one is not).
    """
    if undirected_angle(a.alpha, b.alpha) > math.radians(params.merge_angle_deg):
        return False
    short, long_ = (a, b) if a.length_m <= b.length_m else (b, a)
    for e in (short.start, short.end):
        if abs(float(e @ long_.normal) - long_.rho) > params.merge_offset_m:
            return False
    u = a.direction
    ta = sorted((float(a.start @ u), float(a.end @ u)))
    tb = sorted((float(b.start @ u), float(b.end @ u)))
    gap = max(ta[0], tb[0]) - min(ta[1], tb[1])
    return gap <= params.merge_gap_m


def _merge(cands: list[_Candidate], params: LandmarkParams) -> list[_Candidate]:
    """Step 3: union collinear overlapping walls (repeat until nothing merges)."""
    cands = list(cands)
    changed = True
    while changed:
        changed = False
        for i in range(len(cands)):
            for j in range(i + 1, len(cands)):
                if _mergeable(cands[i].fit, cands[j].fit, params):
                    pts = np.concatenate([cands[i].xy, cands[j].xy])
                    sides = tuple(sorted(set(cands[i].sides) | set(cands[j].sides)))
                    cands[i] = _Candidate(fit_line(pts, params.point_sigma_m), pts, sides)
                    del cands[j]
                    changed = True
                    break
            if changed:
                break
    return cands


def intersect(a: LineFit, b: LineFit) -> tuple[np.ndarray, np.ndarray]:
    """Intersection of two lines and its covariance.

    Solves A p = r with A = [[cos a1, sin a1], [cos a2, sin a2]], r = (rho1, rho2) (Cramer's
    rule). With J = dp/d(rho1, alpha1, rho2, alpha2) = A^-1 [[1, -t1, 0, 0], [0, 0, 1, -t2]],
    t_i = p . (-sin a_i, cos a_i), the covariance is J blockdiag(C1, C2) J^T [m^2].
    The caller must reject (near-)parallel lines first; det(A) = sin(a2 - a1).
    """
    c1, s1, c2, s2 = math.cos(a.alpha), math.sin(a.alpha), math.cos(b.alpha), math.sin(b.alpha)
    det = c1 * s2 - s1 * c2
    p = np.array([(a.rho * s2 - s1 * b.rho) / det, (c1 * b.rho - a.rho * c2) / det])
    ainv = np.array([[s2, -s1], [-c2, c1]]) / det
    t1 = -p[0] * s1 + p[1] * c1
    t2 = -p[0] * s2 + p[1] * c2
    jac = ainv @ np.array([[1.0, -t1, 0.0, 0.0], [0.0, 0.0, 1.0, -t2]])
    cov_in = np.zeros((4, 4))
    cov_in[:2, :2] = a.cov
    cov_in[2:, 2:] = b.cov
    cov = jac @ cov_in @ jac.T
    return p, 0.5 * (cov + cov.T)


def find_corners(walls: list[Wall], params: LandmarkParams) -> list[Corner]:
    """Step 4: corners of every wall pair meeting steeply enough, inside the corner gate
    and reached by one of the two walls; of corners closer than ``corner_merge_m`` to each
    other only the best determined one (smallest trace of its covariance) is kept."""
    corners = []
    min_angle = math.radians(params.corner_angle_min_deg)
    for i in range(len(walls)):
        for j in range(i + 1, len(walls)):
            a, b = walls[i].line, walls[j].line
            ang = undirected_angle(a.alpha, b.alpha)
            if ang < min_angle:
                continue
            p, cov = intersect(a, b)
            near_a = min(np.hypot(*(a.start - p)), np.hypot(*(a.end - p)))
            near_b = min(np.hypot(*(b.start - p)), np.hypot(*(b.end - p)))
            if min(a.n_points, b.n_points) < params.corner_min_points:
                continue
            if max(near_a, near_b) <= params.corner_gate_m and (
                min(near_a, near_b) <= params.corner_reach_m
            ):
                corners.append(Corner(p, cov, (i, j), math.degrees(ang)))
    return _one_per_place(corners, params.corner_merge_m)


def _one_per_place(corners: list[Corner], radius_m: float) -> list[Corner]:
    """The corners left when, taken by ascending trace(cov), each one closer than
    ``radius_m`` [m] to one already kept is dropped (the same corner found from the walls
    of both passes, or from a wall seen twice a little apart); input order is kept."""
    order = sorted(range(len(corners)), key=lambda k: (float(np.trace(corners[k].cov)), k))
    kept: list[int] = []
    for k in order:
        if all(np.hypot(*(corners[k].xy - corners[m].xy)) >= radius_m for m in kept):
            kept.append(k)
    return [corners[k] for k in sorted(kept)]


def estimate_ceiling(z: np.ndarray) -> Ceiling | None:
    """Step 5: median of the per-scan ceiling samples z [m], spread = 1.4826 MAD [m]."""
    z = np.asarray(z, dtype=float)
    z = z[np.isfinite(z)]
    if z.size == 0:
        return None
    med = float(np.median(z))
    return Ceiling(med, float(1.4826 * np.median(np.abs(z - med))), int(z.size))


def detect(sequences: WallBaseSequences, params: LandmarkParams) -> Landmarks:
    """Detect walls, corners and the ceiling over a whole map's sequences (see module doc)."""
    cands: list[_Candidate] = []
    for code, name in ((LEFT, "left"), (RIGHT, "right")):
        rows = sequences.side(code)
        if len(rows) >= 2:
            cands += _extract(rows[:, :2], rows[:, 3], params, name)
    walls = [Wall(c.fit, c.sides) for c in _merge(cands, params)]
    return Landmarks(
        walls, find_corners(walls, params), estimate_ceiling(sequences.ceiling()[:, 0])
    )


def _wall_dict(i: int, w: Wall) -> dict[str, Any]:
    f = w.line
    return {
        "id": i,
        "rho_m": f.rho,
        "alpha_rad": f.alpha,
        "cov": f.cov.tolist(),
        "start": f.start.tolist(),
        "end": f.end.tolist(),
        "length_m": f.length_m,
        "n_points": f.n_points,
        "rms_m": f.rms_m,
        "sides": list(w.sides),
    }


def _corner_dict(i: int, c: Corner) -> dict[str, Any]:
    return {
        "id": i,
        "label": f"C{i}",
        "xy": c.xy.tolist(),
        "cov": c.cov.tolist(),
        "sigma_m": math.sqrt(max(float(np.trace(c.cov)), 0.0)),
        "walls": list(c.walls),
        "angle_deg": c.angle_deg,
    }


def _ceiling_dict(c: Ceiling | None) -> dict[str, Any] | None:
    if c is None:
        return None
    return {"height_m": c.height_m, "spread_m": c.spread_m, "n_scans": c.n_scans}


def to_json(landmarks: Landmarks) -> dict[str, Any]:
    """JSON-ready dict: ``{"walls": [...], "corners": [...], "ceiling": {...} | null}``.

    Coordinates are world-frame metres; ``cov`` entries are the covariances above;
    a corner's ``sigma_m`` = sqrt(trace(cov)).
    """
    return {
        "walls": [_wall_dict(i, w) for i, w in enumerate(landmarks.walls)],
        "corners": [_corner_dict(i, c) for i, c in enumerate(landmarks.corners)],
        "ceiling": _ceiling_dict(landmarks.ceiling),
    }


def to_geojson(landmarks: Landmarks) -> dict[str, Any]:
    """GeoJSON FeatureCollection: walls as LineStrings, corners as Points, ceiling as a
    Feature without geometry.

    Coordinates are the map's local world frame in metres (x, y), not WGS 84; the
    collection says so in its ``crs_note`` member. Properties are those of :func:`to_json`.
    """
    feats: list[dict[str, Any]] = []
    for i, w in enumerate(landmarks.walls):
        props = _wall_dict(i, w)
        coords = [props.pop("start"), props.pop("end")]
        feats.append(
            {
                "type": "Feature",
                "id": f"wall-{i}",
                "geometry": {"type": "LineString", "coordinates": coords},
                "properties": {"kind": "wall", **props},
            }
        )
    for i, c in enumerate(landmarks.corners):
        props = _corner_dict(i, c)
        xy = props.pop("xy")
        feats.append(
            {
                "type": "Feature",
                "id": f"corner-{i}",
                "geometry": {"type": "Point", "coordinates": xy},
                "properties": {"kind": "corner", **props},
            }
        )
    if landmarks.ceiling is not None:
        feats.append(
            {
                "type": "Feature",
                "id": "ceiling",
                "geometry": None,
                "properties": {"kind": "ceiling", **_ceiling_dict(landmarks.ceiling)},
            }
        )
    return {
        "type": "FeatureCollection",
        "crs_note": "local map frame, metres (x forward of the start pose, y left)",
        "features": feats,
    }
