"""Line fitting for wall-base point sequences: total least squares and two extractors.

Lines are kept in Hessian normal form, world frame (2-D, metres):

    x cos(alpha) + y sin(alpha) = rho,    rho >= 0 [m], alpha in (-pi, pi] [rad]

so a wall of any direction has a well-conditioned fit (the thesis regressed y on x, which
breaks on walls parallel to the y axis).

Total least squares (orthogonal regression): with centroid c and centred scatter matrix
S = sum (p_i - c)(p_i - c)^T, the line's direction is S's major eigenvector, its normal
n = (cos alpha, sin alpha) the minor one, and rho = n . c. The fit's covariance follows from
the residual model r_i = p_i . n(alpha) - rho: with t_i = p_i . (-sin alpha, cos alpha) the
position of point i along the line, the Jacobian rows are [-1, t_i], so

    Cov[rho, alpha] = sigma^2 (J^T J)^-1,   J^T J = [[n, -sum t], [-sum t, sum t^2]],
    sigma^2 = max(sum r_i^2 / (n - 2), sigma_floor^2)   [m^2].

Extractors turn one ordered sequence (acquisition order) into index arrays of inliers:

- :func:`incremental_segments` — the thesis's incremental fitting with range-scaled gates;
- :func:`split_merge_segments` — split-and-merge, the reference method of Nguyen et al.,
  "A comparison of line extraction algorithms using 2D laser rangefinder for indoor mobile
  robotics", IROS 2005.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from drivers.angles import wrap_angle


class LineFitError(ValueError):
    """Raised for input a line cannot be fitted to (too few points, bad shapes, NaN)."""


@dataclass(frozen=True)
class LineFit:
    """A total-least-squares line through a set of 2-D points, world frame.

    ``rho`` [m] and ``alpha`` [rad]: Hessian normal form (see the module docstring);
    ``cov``: 2x2 covariance of (rho, alpha) [m^2, m rad; m rad, rad^2]; ``start``/``end``:
    the extreme inliers projected onto the line [m], ``start`` the earlier-acquired end;
    ``n_points``: inlier count; ``rms_m``: RMS orthogonal residual [m].
    """

    rho: float
    alpha: float
    cov: np.ndarray
    start: np.ndarray
    end: np.ndarray
    n_points: int
    rms_m: float

    @property
    def length_m(self) -> float:
        """Segment length |end - start| [m]."""
        return float(np.hypot(*(self.end - self.start)))

    @property
    def normal(self) -> np.ndarray:
        """Unit normal (cos alpha, sin alpha)."""
        return np.array([math.cos(self.alpha), math.sin(self.alpha)])

    @property
    def direction(self) -> np.ndarray:
        """Unit direction (-sin alpha, cos alpha)."""
        return np.array([-math.sin(self.alpha), math.cos(self.alpha)])


def fit_line(xy: np.ndarray, sigma_floor_m: float = 0.01) -> LineFit:
    """Fit a line by total least squares to ``xy`` (n x 2, n >= 2, in acquisition order).

    ``sigma_floor_m`` [m] is the smallest per-point noise the covariance assumes, so a
    perfect fit of few points is not reported as exact.
    """
    xy = np.asarray(xy, dtype=float)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise LineFitError(f"fit_line needs an n x 2 array, got shape {xy.shape}")
    n = xy.shape[0]
    if n < 2:
        raise LineFitError(f"fit_line needs at least 2 points, got {n}")
    if not np.isfinite(xy).all():
        raise LineFitError("fit_line got non-finite coordinates")
    c = xy.mean(axis=0)
    d = xy - c
    sxx = float(d[:, 0] @ d[:, 0])
    syy = float(d[:, 1] @ d[:, 1])
    sxy = float(d[:, 0] @ d[:, 1])
    if sxx + syy <= 0.0:
        raise LineFitError("fit_line got coincident points")
    phi = 0.5 * math.atan2(2.0 * sxy, sxx - syy)  # direction of the major axis
    alpha = phi + 0.5 * math.pi
    rho = c[0] * math.cos(alpha) + c[1] * math.sin(alpha)
    if rho < 0.0:
        rho, alpha = -rho, alpha + math.pi
    alpha = wrap_angle(alpha)
    nrm = np.array([math.cos(alpha), math.sin(alpha)])
    tan = np.array([-nrm[1], nrm[0]])
    r = xy @ nrm - rho
    t = xy @ tan
    ssr = float(r @ r)
    sigma2 = max(ssr / (n - 2), sigma_floor_m**2) if n > 2 else sigma_floor_m**2
    st, stt = float(t.sum()), float(t @ t)
    det = n * stt - st * st
    if det <= 1e-12 * max(1.0, stt * n):
        raise LineFitError("fit_line got points with no extent along the line")
    cov = sigma2 / det * np.array([[stt, st], [st, float(n)]])
    foot = rho * nrm
    t_lo, t_hi = float(t.min()), float(t.max())
    if t[0] > t[-1]:
        t_lo, t_hi = t_hi, t_lo
    return LineFit(
        rho=float(rho),
        alpha=float(alpha),
        cov=cov,
        start=foot + t_lo * tan,
        end=foot + t_hi * tan,
        n_points=n,
        rms_m=math.sqrt(ssr / n),
    )


def incremental_segments(
    xy: np.ndarray,
    ranges_m: np.ndarray,
    k_pp: float,
    k_pl: float,
    failure_limit: int,
) -> list[np.ndarray]:
    """The thesis's incremental line fitting with range-scaled ("dynamic") gates.

    Walks the sequence in order. A line starts from two consecutive points i, i+1 that pass
    the point-to-point gate. Each following point j is tested against

    - D1 = |p_j - p_last| <= k_pp * r_j   (distance to the line's last accepted point), and
    - D2 = |(p_j - c) . n| <= k_pl * r_j  (orthogonal distance to the current TLS line),

    with r_j the point's laser range [m]. A pass adds the point (the TLS line is re-fitted
    from running moments) and resets the failure counter; a failure increments it. After
    ``failure_limit`` consecutive failures the line ends, the failing points are dropped
    and the next line starts at the point after them. Returns each line's inlier indices.
    """
    n = len(xy)
    if n < 2:
        return []
    px = xy[:, 0].tolist()
    py = xy[:, 1].tolist()
    gpp = (k_pp * np.asarray(ranges_m, dtype=float)).tolist()
    gpl = (k_pl * np.asarray(ranges_m, dtype=float)).tolist()
    segments: list[np.ndarray] = []
    atan2, cos, sin, hypot = math.atan2, math.cos, math.sin, math.hypot
    i = 0
    while i < n - 1:
        x0, y0 = px[i], py[i]
        dx1, dy1 = px[i + 1] - x0, py[i + 1] - y0
        if hypot(dx1, dy1) > gpp[i + 1]:
            i += 1
            continue
        # Running moments relative to (x0, y0) keep the sums well conditioned.
        m = 2
        sx, sy = dx1, dy1
        sxx, syy, sxy = dx1 * dx1, dy1 * dy1, dx1 * dy1
        members = [i, i + 1]
        lx, ly = px[i + 1], py[i + 1]
        cx, cy = sx / m, sy / m
        phi = 0.5 * atan2(2.0 * (sxy - sx * cy), (sxx - sx * cx) - (syy - sy * cy))
        nx, ny = -sin(phi), cos(phi)
        fails = 0
        j = i + 2
        while j < n:
            xj, yj = px[j], py[j]
            if (
                hypot(xj - lx, yj - ly) <= gpp[j]
                and abs((xj - x0 - cx) * nx + (yj - y0 - cy) * ny) <= gpl[j]
            ):
                dx, dy = xj - x0, yj - y0
                m += 1
                sx += dx
                sy += dy
                sxx += dx * dx
                syy += dy * dy
                sxy += dx * dy
                cx, cy = sx / m, sy / m
                phi = 0.5 * atan2(2.0 * (sxy - sx * cy), (sxx - sx * cx) - (syy - sy * cy))
                nx, ny = -sin(phi), cos(phi)
                members.append(j)
                lx, ly = xj, yj
                fails = 0
            else:
                fails += 1
                if fails >= failure_limit:
                    break
            j += 1
        segments.append(np.asarray(members, dtype=np.intp))
        i = j + 1 if j < n else n
    return segments


def split_merge_segments(
    xy: np.ndarray,
    ranges_m: np.ndarray,
    k_pp: float,
    k_pl: float,
) -> list[np.ndarray]:
    """Split-and-merge (Nguyen et al. 2005's reference method) with range-scaled thresholds.

    1. Gaps: the sequence is cut where consecutive points are farther apart than k_pp * r.
    2. Split: for each piece, the point farthest from the chord between the piece's end
       points (the iterative-end-point-fit split test Nguyen et al. describe) is found, in
       units of its own threshold k_pl * r; if it exceeds 1 the piece is split after that
       point (which ends the first half) and both halves are examined again.
    3. Merge: adjacent pieces (not across a gap) are joined while the TLS line of their
       union keeps every point within k_pl * r.

    Returns each line's inlier indices (contiguous runs of the sequence).
    """
    n = len(xy)
    if n < 2:
        return []
    r = np.asarray(ranges_m, dtype=float)
    step = np.hypot(*np.diff(xy, axis=0).T)
    cuts = np.flatnonzero(step > k_pp * r[1:]) + 1
    bounds = np.concatenate(([0], cuts, [n]))
    thr = k_pl * r
    pieces: list[tuple[int, int]] = []  # half-open [a, b)
    stack = [(int(a), int(b)) for a, b in itertools.pairwise(bounds.tolist()) if b - a >= 2]
    while stack:
        a, b = stack.pop()
        if b - a <= 2:
            pieces.append((a, b))
            continue
        p0, p1 = xy[a], xy[b - 1]
        d = p1 - p0
        length = math.hypot(d[0], d[1])
        seg = xy[a:b] - p0
        if length > 0.0:
            dist = np.abs(seg[:, 0] * d[1] - seg[:, 1] * d[0]) / length
        else:
            dist = np.hypot(seg[:, 0], seg[:, 1])
        score = dist / thr[a:b]
        k = int(np.argmax(score))
        if score[k] <= 1.0 or k in (0, b - a - 1):
            pieces.append((a, b))
        else:
            stack.append((a, a + k + 1))
            stack.append((a + k + 1, b))
    pieces.sort()
    gap_starts = set(cuts.tolist())
    merged: list[tuple[int, int]] = []
    for a, b in pieces:
        if (
            merged
            and merged[-1][1] == a
            and a not in gap_starts
            and _fits_within(xy, thr, merged[-1][0], b)
        ):
            merged[-1] = (merged[-1][0], b)
        else:
            merged.append((a, b))
    return [np.arange(a, b, dtype=np.intp) for a, b in merged]


def _fits_within(xy: np.ndarray, thr: np.ndarray, a: int, b: int) -> bool:
    """True when the TLS line through xy[a:b] keeps every point within its threshold."""
    d = xy[a:b] - xy[a:b].mean(axis=0)
    sxx, syy, sxy = d[:, 0] @ d[:, 0], d[:, 1] @ d[:, 1], d[:, 0] @ d[:, 1]
    phi = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    res = np.abs(d @ np.array([-math.sin(phi), math.cos(phi)]))
    return bool((res <= thr[a:b]).all())
