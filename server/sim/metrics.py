"""Accuracy metrics of a simulated run against its truth (used by :mod:`server.sim.evaluate`).

Frames: the estimator's frame is fixed at the world's start pose S = (xs, ys, ths); a pose
or point q in it is S (+) q in the world: p_w = R(ths) p + (xs, ys), theta_w = theta + ths.
"""

from __future__ import annotations

import math

import numpy as np

from drivers.angles import wrap_angle
from drivers.sim.world import World

#: Along-wall bin length [m] and the fewest points per pass a bin needs.
BIN_M = 0.5
MIN_BIN_POINTS = 5
MIN_WALL_LENGTH_M = 1.0


def start_to_world(start: tuple[float, float, float], xyz: np.ndarray) -> np.ndarray:
    """Points (N, 2 or 3) in the start frame -> world frame (z unchanged)."""
    xs, ys, ths = start
    c, s = math.cos(ths), math.sin(ths)
    out = np.array(xyz, dtype=float, copy=True)
    out[:, 0] = xs + c * xyz[:, 0] - s * xyz[:, 1]
    out[:, 1] = ys + s * xyz[:, 0] + c * xyz[:, 1]
    return out


def world_to_start(start: tuple[float, float, float], xy: np.ndarray) -> np.ndarray:
    """Points (N, 2) in the world frame -> the start frame (the inverse of
    :func:`start_to_world`)."""
    xs, ys, ths = start
    c, s = math.cos(ths), math.sin(ths)
    d = np.asarray(xy, dtype=float).reshape(-1, 2) - (xs, ys)
    return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])


def poses_to_start(start: tuple[float, float, float], poses: np.ndarray) -> np.ndarray:
    """Poses (N, 3) x, y [m], theta [rad] in the world frame -> the start frame:
    ``(R(-theta_s) (p - p_s), wrap(theta - theta_s))``."""
    q = np.asarray(poses, dtype=float).reshape(-1, 3)
    return np.column_stack([world_to_start(start, q[:, :2]), wrap_angle(q[:, 2] - start[2])])


def loop_closure_error(
    start: tuple[float, float, float], est_end_xy: np.ndarray, true_end: np.ndarray
) -> float:
    """How far [m] the estimated end of a lap (start frame) is from the true end, both
    relative to the start."""
    return float(np.hypot(*(np.asarray(est_end_xy) - world_to_start(start, true_end[:2])[0])))


def world_trajectory_error(
    est_t: np.ndarray, est_xy: np.ndarray, est_theta: np.ndarray, true_pose: np.ndarray | None
) -> dict[str, float]:
    """Position RMS and max [m] and heading RMS [deg] of world-frame estimates, compared
    as they are (no alignment; for a recording's start-aligned figures see
    :func:`server.io.replay.start_aligned_trajectory_error`).

    ``est_xy`` (N, 2), ``est_theta`` (N,) at times ``est_t``; ``true_pose`` (N, 3) the true
    (x, y, theta) at the same times. Empty input gives NaN figures.
    """
    if len(est_t) == 0 or true_pose is None:
        return {"rms_m": math.nan, "max_m": math.nan, "rms_deg": math.nan}
    d = np.linalg.norm(est_xy - true_pose[:, :2], axis=1)
    dth = wrap_angle(est_theta - true_pose[:, 2])
    return {
        "rms_m": float(np.sqrt(np.mean(d**2))),
        "max_m": float(np.max(d)),
        "rms_deg": float(np.degrees(np.sqrt(np.mean(dth**2)))),
    }


def align_rigid_2d(
    src_xy: np.ndarray, src_theta: np.ndarray, dst_xy: np.ndarray, dst_theta: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Map a trajectory in a foreign frame (the NorthStar's) onto the world, best fit.

    The rotation phi is the circular mean of dst_theta - src_theta (the heading offset the
    estimator must also find); the translation is the least-squares one for that rotation,
    mean(dst - R(phi) src). Returns the aligned (xy (N, 2), theta (N,)).
    """
    phi = math.atan2(np.mean(np.sin(dst_theta - src_theta)), np.mean(np.cos(dst_theta - src_theta)))
    c, s = math.cos(phi), math.sin(phi)
    rot = np.column_stack(
        [c * src_xy[:, 0] - s * src_xy[:, 1], s * src_xy[:, 0] + c * src_xy[:, 1]]
    )
    shift = np.mean(dst_xy - rot, axis=0)
    return rot + shift, wrap_angle(src_theta + phi)


def map_error(world: World, points_world: np.ndarray, solid: np.ndarray) -> dict[str, float]:
    """Median, 90th percentile and RMS [m] of each map point's distance to its true surface.

    ``solid`` (N,) is the solid (or plane) the point's beam truly hit
    (:meth:`drivers.sim.world.World.surface_distance`); points whose beam hit nothing are
    ignored.
    """
    keep = solid != -3
    d = world.surface_distance(points_world[keep], solid[keep])
    d = d[np.isfinite(d)]
    if len(d) == 0:
        return {"median_m": math.nan, "p90_m": math.nan, "rms_m": math.nan}
    return {
        "median_m": float(np.median(d)),
        "p90_m": float(np.percentile(d, 90)),
        "rms_m": float(np.sqrt(np.mean(d**2))),
    }


def position_error(
    points_world: np.ndarray, true_points: np.ndarray, heading: np.ndarray
) -> dict[str, float]:
    """How far each map point lies from the true point its beam hit, in every direction.

    ``points_world`` (N, 3) the map points in the world frame, ``true_points`` (N, 3) where
    their beams truly hit (NaN rows, beams that hit nothing, are ignored), ``heading`` (N,)
    [rad] the robot's true heading at each beam time (the push-broom's direction of
    travel: the scan plane's normal). With e = p - p_true: ``position`` {median_m, p90_m,
    rms_m} of |e| (3-D) and ``along_track_p90_m`` the 90th percentile of
    |e_x cos(heading) + e_y sin(heading)|, the component a surface metric cannot see on
    walls parallel to the travel.
    """
    keep = np.all(np.isfinite(true_points), axis=1)
    e = np.asarray(points_world, dtype=float)[keep] - true_points[keep]
    if len(e) == 0:
        nan = {"median_m": math.nan, "p90_m": math.nan, "rms_m": math.nan}
        return {"position": nan, "along_track_p90_m": math.nan}
    d = np.linalg.norm(e, axis=1)
    along = e[:, 0] * np.cos(heading[keep]) + e[:, 1] * np.sin(heading[keep])
    return {
        "position": {
            "median_m": float(np.median(d)),
            "p90_m": float(np.percentile(d, 90)),
            "rms_m": float(np.sqrt(np.mean(d**2))),
        },
        "along_track_p90_m": float(np.percentile(np.abs(along), 90)),
    }


def two_pass_lateral_offset(
    world: World,
    points_world: np.ndarray,
    solid: np.ndarray,
    t: np.ndarray,
    second_pass_t: float | None,
) -> float | None:
    """Sideways shift [m] between the same wall seen on the first and on the second pass.

    For every wall solid at least MIN_WALL_LENGTH_M long, the map points whose beams truly
    hit it are expressed in the wall's frame: ``along`` its long axis and ``offset`` along
    its horizontal normal. Along the wall, bins of BIN_M; in each bin with at least
    MIN_BIN_POINTS points from each pass (pass 1: beam time < ``second_pass_t``, pass 2:
    after), the bin's shift is |mean offset pass 1 - mean offset pass 2|. The result is the
    median shift over all such bins of all walls (None if there is no second pass or no bin
    seen on both): the thesis's "same physical point, different lateral coordinate" figure.
    """
    if second_pass_t is None:
        return None
    shifts: list[float] = []
    walls = np.flatnonzero(world.kinds == "wall")
    for w in walls:
        hx, hy = world.half[w, 0], world.half[w, 1]
        if 2 * max(hx, hy) < MIN_WALL_LENGTH_M:
            continue
        sel = solid == w
        if sel.sum() < 2 * MIN_BIN_POINTS:
            continue
        local = world.to_local(points_world[sel], np.full(int(sel.sum()), w))
        along, offset = (local[:, 0], local[:, 1]) if hx >= hy else (local[:, 1], local[:, 0])
        second = t[sel] >= second_pass_t
        bins = np.floor(along / BIN_M).astype(np.int64)
        for b in np.unique(bins):
            in_bin = bins == b
            p1, p2 = in_bin & ~second, in_bin & second
            if p1.sum() >= MIN_BIN_POINTS and p2.sum() >= MIN_BIN_POINTS:
                shifts.append(abs(float(offset[p1].mean() - offset[p2].mean())))
    return float(np.median(shifts)) if shifts else None


def longest_stay(t: np.ndarray, xy: np.ndarray, radius_m: float, sample_s: float = 0.25) -> float:
    """The longest time [s] the positions ``xy`` (N, 2) [m] at times ``t`` (N,) stayed
    within ``radius_m`` of one spot: max over i of t_j - t_i, with j the last sample of the
    unbroken run after i whose positions all lie within ``radius_m`` of the position at
    t_i. Evaluated on samples ``sample_s`` apart (the run's end included)."""
    if len(t) == 0:
        return 0.0
    grid = np.arange(t[0], t[-1], sample_s)
    grid = np.append(grid, t[-1])
    p = np.column_stack([np.interp(grid, t, xy[:, 0]), np.interp(grid, t, xy[:, 1])])
    best = 0.0
    for i in range(len(grid)):
        away = np.flatnonzero(np.hypot(*(p[i:] - p[i]).T) > radius_m)
        j = i + int(away[0]) - 1 if away.size else len(grid) - 1
        best = max(best, float(grid[j] - grid[i]))
    return best


def path_length(xy: np.ndarray) -> float:
    """Length [m] of the polyline ``xy`` (N, 2)."""
    return float(np.hypot(*np.diff(xy, axis=0).T).sum()) if len(xy) > 1 else 0.0
