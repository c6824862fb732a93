"""The smoother's observation sources: NorthStar headings, NorthStar distances, wall lines.

Each is a :class:`server.core.estimation.smoother.FactorSource`: measurements are buffered
per keyframe (already moved into the keyframe's frame by the odometry motion), and a closed
keyframe's measurements become factors. Every factor's noise is robust: a heading's
Huber (threshold ``huber_k`` whitened s.d.: a NorthStar spot with a strong bias costs
linearly, not quadratically), a wall point's Cauchy (``cauchy_k``: weight ``1 / (1 +
(e / k)^2)``, so the points of a door recess or a person a decimetre off the wall, dozens
of s.d., have next to no say, however many there are in a row). The points that see a
wall again after a loop are Cauchy's too: after a lap the point gate can take a cabinet
front for the start's wall, and with a Huber's linear pull (as they once had) six such
points turned development random:1012's pose by 2 degrees. Loops close through the tie
between lines below, and through points the drift leaves within a few s.d.

**Headings** (``"heading"``, measurement: a world-frame NorthStar heading [rad], the
pipeline's :class:`server.core.estimation.heading.NorthStarAlignment` applied). The
readings of keyframe k, each moved to the keyframe by the odometry's turn since it
(``theta_i - dtheta_i``), give one measurement, their circular mean ``z_k``; the factor is

    e = wrap(theta_k - z_k),  H = (0, 0, 1),
    sigma_k = heading_sigma * sqrt(window_m / travel_k)

so a window of ``window_m`` (``ekf.heading_window_m``) of travel carries the information
of one reading of s.d. ``heading_sigma`` (the NorthStar's error is a bias correlated over
metres, as in :class:`server.core.estimation.heading.HeadingWindow`), and a keyframe at
rest (travel < ``MIN_HEADING_TRAVEL_M``) none.

**Distances** (``"northstar_xy"``, measurement: ``(xy, odometry_xy, driven_m)``, a
NorthStar reading's x/y [m] in its room frame or None without a fix, the odometry position
[m] in the start frame and the distance driven [m] at its time). The readings of one room
visit against the odometry positions give the ratio ``c`` of true to odometry distance
and its variance (:class:`server.core.estimation.distance_scale.DistanceScaleWindow`),
which is ``1 + s_dist``; the factor on the calibration variable is::

    e = s_dist - (c - 1),   H = (0, 0, 1),   sigma = sqrt(var(c))

added when the keyframe that holds the visit's end closes (a visit still open when the
last keyframe closes ends there). Every keyframe's odometry factor scales its
translation by ``1 + s_dist``, so one visit rescales the whole run, before it too.

**Walls** (``"walls"``, measurement: ``(p, side)``, a wall-base point (x, y) [m] in the
robot frame at its time and its side, 1 left / -1 right). Walls are infinite lines
``l_j = (rho_j, alpha_j)``, ``X cos alpha + Y sin alpha = rho`` in the start frame (gtsam
``Point2`` variables), each with its known extent along ``(-sin alpha, cos alpha)``. A
keyframe's point ``q`` (in the keyframe's frame) on wall j gives the point-to-line factor
between pose ``X_k = (x, y, theta)`` and the wall::

    w = (x, y) + R(theta) q,   e = w . n(alpha_j) - rho_j   [m],   s.d. point_sigma_m
    de/d(v, omega) = (n_r, n_r . (-q_y, q_x)),   n_r = (cos(alpha_j - theta), sin(alpha_j - theta))
    de/d(rho_j, alpha_j) = (-1, w . (-sin alpha_j, cos alpha_j))

(the pose Jacobian in gtsam's body-frame tangent space: ``d(x, y) = R(theta) dv``). A
keyframe's points on one wall are one factor of as many rows, each row behind its own
Cauchy (:func:`_points_error`: the error and the linear system of one robust factor per
point, for a keyframe's dozen or so points one call into Python instead of a dozen).

Association of a point, put into the start frame with the keyframe's current estimate:
the wall nearest to it within ``point_gate_m``, whose extent (plus ``extent_margin_m``)
contains it and whose normal its beam (from the keyframe's origin) meets within
``max_incidence_deg`` (near a corner a point of the next wall is close to the previous
wall's line, but its beam runs along that line). A side's points that no wall explains
(at least ``wall_min_points``) are fitted with a TLS line
(:func:`server.core.landmarks.line_fit.fit_line`): a *segment*, unless it fits badly (RMS
above ``wall_max_residual_m``: a corner, a door frame) or is shorter than
``wall_min_length_m``. A segment whose normal is within ``assoc_angle_deg`` of a wall's,
whose mid-point is within ``min(assoc_offset_m, assoc_offset_min_m + assoc_offset_per_m d)``
of that wall's line (``d`` the distance driven since the wall was last seen: a door
recess or a cabinet front beside a wall just seen is another surface) and which lies at
most ``assoc_gap_m`` past its extent is that wall seen again (beyond a door; or after a
lap, when the pose has drifted past the point gate); otherwise it starts a new wall
(initial value: the segment). Either way its points become factors of that wall (a recess's
points too: the Cauchy takes their say away). A wall's normal points away from the
robot that first saw it, as a segment's does (``rho_m >= 0``), so the angle test also
tells the two faces of a thin wall apart. A wall seen again after
``loop_min_m`` of travel closes a loop (:meth:`Smoother.note_loop_closure`): its factors
tie the current pose to poses of long ago, and iSAM2 moves them all.

After a lap the drift is often larger than those gates (decimetres across, degrees), and
the wall of the start seen again becomes a new wall whose points then keep to it. So each
keyframe checks the walls it observed: a wall ``j`` started at least ``loop_min_m`` of
travel after a wall ``i`` was last seen (or last seen before a re-observation that came
after ``j`` began: the start's wall, met again directly, still ties the lap's new wall
to it), once both extents span ``loop_min_length_m`` (a door recess's half metre of
wall, 0.13 m behind its wall, tied development random:1016's return to it), is ``i``
seen again if its normal is within ``loop_angle_deg`` of ``i``'s, the mid-point of its
extent within ``loop_offset_m`` of ``i``'s line and its extent at most ``loop_gap_m``
past ``i``'s (the nearest such ``i`` by offset; the gates of the filter's re-observation
test, :meth:`server.core.estimation.slam.WallSlamEKF._same_wall`).
The loop is closed by a factor that makes the two lines one::

    e = (rho_j - rho_i, wrap(alpha_j - alpha_i)),   H_i = -I,   H_j = I,
    s.d. (point_sigma_m [m], point_sigma_m / 1 m [rad]) behind the Huber

(the Huber's linear pull: it starts dozens of s.d. off), and ``j`` closes no further loop.

**Right angles** (``square_sigma_deg`` > 0). Buildings are mostly walls at right angles
to each other, and a corridor entered for the first time has no wall seen before: its
direction, and with it the heading of every pose that sees it, comes from the odometry
through the turn alone (a 1 % turn scale error is 0.9 degrees per right-angle turn). So a
new wall ``j`` whose initial normal is within ``square_gate_deg`` of ``alpha_0 + m pi/2``
(wall 0 the first wall of the run, ``m`` the nearest integer, fixed when ``j`` begins) is
tied to that direction::

    e = wrap(alpha_j - alpha_0 - m pi/2),   H_0 = (0, -1),   H_j = (0, 1),
    s.d. square_sigma_deg behind a Cauchy (cauchy_k)

A wall a few degrees off the right angles (a building that is not square) is tens of s.d.
off, where the Cauchy leaves it next to no say; one beyond the gate is not tied at all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L

from drivers.omnidrive import DriveLayout
from server.core.estimation.distance_scale import DistanceScaleWindow, ScaleMeasurement
from server.core.estimation.smoother import CALIBRATION, Keyframe, Smoother, compose
from server.core.estimation.smoother_edges import EdgeSource
from server.core.kinematics import wrap_angle
from server.core.landmarks.line_fit import LineFitError, fit_line
from server.core.landmarks.wall_base import LEFT, RIGHT
from server.core.params import FilterParams, SlamParams, SmootherParams

#: A keyframe that moved less than this [m] observes no heading (no new bias sample).
MIN_HEADING_TRAVEL_M = 0.01
#: The coarse association pass (on the walls' last refreshed estimates) widens every gate
#: by this factor; its candidates are then refreshed from iSAM2 and gated exactly.
COARSE_SLACK = 2.0


def robust(params: SmootherParams, base: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
    """``base`` behind a Huber M-estimator of threshold ``params.huber_k``."""
    return gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(params.huber_k), base
    )


class HeadingSource:
    """NorthStar headings: one robust heading factor per keyframe (module docstring)."""

    name = "heading"

    def __init__(self, params: SmootherParams, ekf: FilterParams) -> None:
        self.params, self.ekf = params, ekf
        self._sums: dict[int, list[float]] = {}

    def set_params(self, params: SmootherParams, ekf: FilterParams) -> None:
        """New noise from the next closed keyframe on."""
        self.params, self.ekf = params, ekf

    def add(self, k: int, relative: np.ndarray, t: float, measurement: float) -> None:
        """A world-frame heading [rad] at ``t``, moved to keyframe k by ``relative``'s turn."""
        theta = float(measurement)
        if not math.isfinite(theta):
            return
        z = theta - float(relative[2])
        acc = self._sums.setdefault(k, [0.0, 0.0])
        acc[0] += math.sin(z)
        acc[1] += math.cos(z)

    def close(
        self,
        frame: Keyframe,
        smoother: Smoother,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
    ) -> None:
        acc = self._sums.pop(frame.k, None)
        if acc is None or frame.travel_m < MIN_HEADING_TRAVEL_M:
            return
        z = math.atan2(acc[0], acc[1])
        window = max(self.ekf.heading_window_m, frame.travel_m)
        sigma = math.radians(self.params.heading_sigma_deg) * math.sqrt(window / frame.travel_m)
        noise = robust(self.params, gtsam.noiseModel.Isotropic.Sigma(1, sigma))
        graph.add(gtsam.CustomFactor(noise, [frame.key], _heading_error(z)))


def _heading_error(z: float):
    jac = np.array([[0.0, 0.0, 1.0]])

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> np.ndarray:
        theta = v.atPose2(this.keys()[0]).theta()
        if H is not None:
            H[0] = jac
        return np.array([wrap_angle(theta - z)])

    return error


class DistanceSource:
    """NorthStar x/y: one factor on the distance scale per room visit (module docstring)."""

    name = "northstar_xy"

    def __init__(self, slam: SlamParams) -> None:
        self.window = DistanceScaleWindow.from_params(slam)
        #: the filter's switch: ``slam.distance_scale_std = 0`` leaves the distances unused
        self.enabled = slam.distance_scale_std > 0.0
        self._done: list[ScaleMeasurement] = []

    def add(self, k: int, relative: np.ndarray, t: float, measurement: tuple) -> None:
        """One reading ``(xy or None, odometry (x, y), driven_m)`` at ``t``."""
        if not self.enabled:
            return
        xy, odo, driven = measurement
        done = self.window.add(xy, odo, driven)
        if done is not None:
            self._done.append(done)

    def close(
        self,
        frame: Keyframe,
        smoother: Smoother,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
    ) -> None:
        if math.isinf(frame.t_next):
            done = self.window.close()
            if done is not None:
                self._done.append(done)
        for m in self._done:
            noise = gtsam.noiseModel.Isotropic.Sigma(1, math.sqrt(m.variance))
            graph.add(gtsam.CustomFactor(noise, [CALIBRATION], _scale_error(m.ratio - 1.0)))
        self._done.clear()


def _scale_error(z: float):
    jac = np.array([[0.0, 0.0, 1.0]])

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> np.ndarray:
        scale = float(v.atVector(this.keys()[0])[2])
        if H is not None:
            H[0] = jac
        return np.array([scale - z])

    return error


def _nearest_line(cand: np.ndarray, lines: np.ndarray, ok: np.ndarray, ends: np.ndarray) -> int:
    """The wall of ``cand`` (lines (M, 2) rho [m], alpha [rad]) passing its gates ``ok``
    whose line is nearest the mid-point of the segment ``ends`` (2, 2) [m]."""
    mid = ends.mean(axis=0)
    off = np.abs(mid[0] * np.cos(lines[:, 1]) + mid[1] * np.sin(lines[:, 1]) - lines[:, 0])
    off[~ok] = np.inf
    return int(cand[int(np.argmin(off))])


def _same_line_error(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> np.ndarray:
    """Two walls' lines (rho [m], alpha [rad]) made one: ``L_j - L_i``, the angle wrapped."""
    keys = this.keys()
    li, lj = np.asarray(v.atPoint2(keys[0])), np.asarray(v.atPoint2(keys[1]))
    if H is not None:
        H[0] = -np.eye(2)
        H[1] = np.eye(2)
    return np.array([lj[0] - li[0], wrap_angle(float(lj[1] - li[1]))])


def _square_error(right: float):
    """Wall ``j``'s normal ``right`` [rad] from wall 0's: ``wrap(alpha_j - alpha_0 - right)``
    (module docstring, *Right angles*)."""

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> np.ndarray:
        keys = this.keys()
        a0, aj = v.atPoint2(keys[0])[1], v.atPoint2(keys[1])[1]
        if H is not None:
            H[0] = np.array([[0.0, -1.0]])
            H[1] = np.array([[0.0, 1.0]])
        return np.array([wrap_angle(float(aj - a0 - right))])

    return error


def _points_error(q: np.ndarray, sigma: float, k: float):
    """The point-to-line errors of a keyframe's points ``q`` (m, 2) [m] on one wall (module
    docstring), each behind its own Cauchy, as one factor of ``m`` rows on a unit noise
    model: what gtsam's robust noise model does for a factor of one point, done row by row
    (one Python call per keyframe and wall instead of one per point: the calls, not the
    arithmetic, were most of the smoother's time). With ``u_i = e_i / sigma`` and the
    Cauchy's loss ``rho(u) = k^2 / 2 log(1 + u^2 / k^2)``, weight ``w(u) = 1 / (1 + u^2 /
    k^2)``:

    - evaluated (``H`` None: the graph's error, which Levenberg-Marquardt compares), row i
      is ``sign(u_i) sqrt(2 rho(u_i))``, so the factor's error ``|r|^2 / 2`` is the sum of
      the points' robust losses;
    - linearized, row i is ``sqrt(w(u_i)) u_i`` with Jacobian rows ``sqrt(w(u_i)) / sigma
      de_i/dx``: the iteratively reweighted rows of ``Robust.WhitenSystem``.
    """
    qx, qy = np.array(q[:, 0], dtype=float), np.array(q[:, 1], dtype=float)
    k2 = k * k

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> np.ndarray:
        keys = this.keys()
        pose = v.atPose2(keys[0])
        rho, a = v.atPoint2(keys[1])
        x, y, th = pose.x(), pose.y(), pose.theta()
        c, s = math.cos(th), math.sin(th)
        wx, wy = x + c * qx - s * qy, y + s * qx + c * qy
        ca, sa = math.cos(a), math.sin(a)
        u = (wx * ca + wy * sa - rho) / sigma
        if H is None:
            return np.copysign(np.sqrt(k2 * np.log1p(u * u / k2)), u)
        r = np.sqrt(k2 / (k2 + u * u))
        g = r / sigma
        cr, sr = math.cos(a - th), math.sin(a - th)
        H[0] = np.column_stack([cr * g, sr * g, (sr * qx - cr * qy) * g])
        H[1] = np.column_stack([-g, (wy * ca - wx * sa) * g])
        return r * u

    return error


@dataclass
class _Walls:
    """The walls' bookkeeping: line estimates (rho, alpha) as of their last refresh, extent
    along (-sin alpha, cos alpha) [m], distance driven when last seen [m], points."""

    lines: list[np.ndarray] = field(default_factory=list)
    t_min: list[float] = field(default_factory=list)
    t_max: list[float] = field(default_factory=list)
    seen_at_m: list[float] = field(default_factory=list)
    hits: list[int] = field(default_factory=list)
    #: distance driven when each wall was started [m]
    born_at_m: list[float] = field(default_factory=list)
    #: the wall of long ago each wall was found to be (the loop it closed), -1 for none
    twin: list[int] = field(default_factory=list)
    #: the last stretch (from, to) [m] of at least loop_min_m during which each wall went
    #: unseen, ended by a direct re-observation; (-inf, -inf) while there was none
    gap_m: list[tuple[float, float]] = field(default_factory=list)

    def unseen_before(self, i: int, at_m: float, span_m: float) -> bool:
        """Wall i went unseen from ``span_m`` before ``at_m`` [m] until ``at_m``: it is
        unseen since, or a re-observation after ``at_m`` ended that stretch (the start's
        wall, seen again directly, is still the one the lap's new wall comes back to)."""
        if at_m - self.seen_at_m[i] >= span_m:
            return True
        start, end = self.gap_m[i]
        return at_m - start >= span_m and end >= at_m


class WallLineSource:
    """Wall lines as landmarks: point-to-line factors (module docstring)."""

    name = "walls"

    def __init__(self, params: SmootherParams) -> None:
        self.params = params
        self._points: dict[int, dict[int, list[np.ndarray]]] = {}
        self._walls = _Walls()

    def set_params(self, params: SmootherParams, ekf: FilterParams) -> None:
        """New gates and noise from the next closed keyframe on."""
        self.params = params

    @property
    def n_walls(self) -> int:
        """Walls in the graph."""
        return len(self._walls.lines)

    def walls(self, smoother: Smoother) -> np.ndarray:
        """(M, 5) rho [m], alpha [rad], extent t_min, t_max [m], points: the smoothed walls."""
        w = self._walls
        out = np.zeros((len(w.lines), 5))
        for j in range(len(w.lines)):
            out[j, :2] = smoother.estimate_vector(L(j))
        out[:, 2], out[:, 3], out[:, 4] = w.t_min, w.t_max, w.hits
        return out

    def add(self, k: int, relative: np.ndarray, t: float, measurement: tuple) -> None:
        """A wall-base point ``(p, side)`` (robot frame at ``t``), into keyframe k's frame."""
        p, side = measurement
        if side not in (LEFT, RIGHT):
            raise ValueError(f"side code must be {LEFT} or {RIGHT}, got {side}")
        p = np.asarray(p, dtype=float)[:2]
        if not np.isfinite(p).all():
            return
        q = compose(relative, np.array([p[0], p[1], 0.0]))[:2]
        self._points.setdefault(k, {LEFT: [], RIGHT: []})[side].append(q)

    def close(
        self,
        frame: Keyframe,
        smoother: Smoother,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
    ) -> None:
        sides = self._points.pop(frame.k, None)
        if sides is None:
            return
        observed: set[int] = set()
        p = self.params
        for pts in sides.values():
            if not pts:
                continue
            q = np.array(pts)
            world = compose(frame.pose, np.column_stack([q, np.zeros(len(q))]))[:, :2]
            wall = self._associate_points(q, world, frame.pose, smoother)
            free = wall < 0
            if free.sum() >= self.params.wall_min_points:
                j = self._segment(q[free], world[free], frame, smoother, graph, values)
                if j is not None:
                    wall[free] = j
            for j in np.unique(wall[wall >= 0]).tolist():
                mine = wall == j
                self._observed(j, world[mine], frame, smoother)
                graph.add(
                    gtsam.CustomFactor(
                        gtsam.noiseModel.Unit.Create(int(mine.sum())),
                        [frame.key, L(j)],
                        _points_error(q[mine], p.point_sigma_m, p.cauchy_k),
                    )
                )
                observed.add(j)
        for j in sorted(observed):
            self._close_loop(j, smoother, graph)

    def _close_loop(self, j: int, smoother: Smoother, graph: gtsam.NonlinearFactorGraph) -> None:
        """Wall j is a wall of long ago seen again (module docstring): tie the two lines."""
        w, p = self._walls, self.params
        if w.twin[j] >= 0 or w.t_max[j] - w.t_min[j] < p.loop_min_length_m:
            return
        cand = np.array(
            [
                i
                for i in range(len(w.lines))
                if i != j
                and w.twin[i] < 0
                and w.unseen_before(i, w.born_at_m[j], p.loop_min_m)
                and w.t_max[i] - w.t_min[i] >= p.loop_min_length_m
            ],
            dtype=np.int64,
        )
        if cand.size == 0:
            return
        rho_j, a_j = smoother.estimate_vector(L(j))
        d_j = np.array([-math.sin(a_j), math.cos(a_j)])
        n_j = np.array([math.cos(a_j), math.sin(a_j)])
        ends = rho_j * n_j + np.outer([w.t_min[j], w.t_max[j]], d_j)
        lines = self._refresh(cand, smoother)
        ok = self._segment_gates(
            lines,
            np.array(w.t_min)[cand],
            np.array(w.t_max)[cand],
            float(a_j),
            ends,
            1.0,
            (p.loop_angle_deg, p.loop_offset_m, p.loop_gap_m),
        )
        if not ok.any():
            return
        i = _nearest_line(cand, lines, ok, ends)
        sigma = self.params.point_sigma_m
        noise = robust(p, gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma, sigma])))
        graph.add(gtsam.CustomFactor(noise, [L(i), L(j)], _same_line_error))
        w.twin[j] = i
        smoother.note_loop_closure()

    def _observed(self, j: int, world: np.ndarray, frame: Keyframe, smoother: Smoother) -> None:
        """Wall j explains ``world`` (n, 2): extend its extent; a loop closure is noted
        (and the stretch unseen kept) when it was last seen ``loop_min_m`` of travel ago."""
        w = self._walls
        if frame.odometry_m - w.seen_at_m[j] >= self.params.loop_min_m:
            w.gap_m[j] = (w.seen_at_m[j], frame.odometry_m)
            smoother.note_loop_closure()
        a = w.lines[j][1]
        t = world @ np.array([-math.sin(a), math.cos(a)])
        w.t_min[j] = min(w.t_min[j], float(t.min()))
        w.t_max[j] = max(w.t_max[j], float(t.max()))
        w.seen_at_m[j] = frame.odometry_m + frame.travel_m
        w.hits[j] += len(world)

    def _refresh(self, idx: np.ndarray, smoother: Smoother) -> np.ndarray:
        """The current estimates (len(idx), 2) of walls ``idx``, stored for the next pass."""
        w = self._walls
        for j in idx.tolist():
            w.lines[j] = smoother.estimate_vector(L(j))
        return np.array([w.lines[j] for j in idx.tolist()]).reshape(-1, 2)

    def _associate_points(
        self, q: np.ndarray, world: np.ndarray, pose: np.ndarray, smoother: Smoother
    ) -> np.ndarray:
        """Each point's wall index, -1 for none (module docstring)."""
        out = np.full(len(q), -1, dtype=np.int64)
        w = self._walls
        if not w.lines:
            return out
        t_min, t_max = np.array(w.t_min), np.array(w.t_max)
        ok = self._point_gates(np.array(w.lines), t_min, t_max, world, pose, COARSE_SLACK)
        cand = np.flatnonzero(ok.any(axis=0))
        if cand.size == 0:
            return out
        lines = self._refresh(cand, smoother)
        ok = self._point_gates(lines, t_min[cand], t_max[cand], world, pose, 1.0)
        dist = np.abs(world @ np.stack([np.cos(lines[:, 1]), np.sin(lines[:, 1])]) - lines[:, 0])
        dist[~ok] = np.inf
        best = np.argmin(dist, axis=1)
        hit = np.isfinite(dist[np.arange(len(q)), best])
        out[hit] = cand[best[hit]]
        return out

    def _point_gates(
        self,
        lines: np.ndarray,
        t_min: np.ndarray,
        t_max: np.ndarray,
        world: np.ndarray,
        pose: np.ndarray,
        slack: float,
    ) -> np.ndarray:
        """(n, M): point i may be on wall j (distance, extent, incidence), gates x slack."""
        p = self.params
        ca, sa = np.cos(lines[:, 1]), np.sin(lines[:, 1])
        dist = np.abs(world[:, :1] * ca + world[:, 1:] * sa - lines[:, 0])
        t = -world[:, :1] * sa + world[:, 1:] * ca
        margin = slack * p.extent_margin_m
        inside = (t >= t_min - margin) & (t <= t_max + margin)
        beam = world - pose[:2]
        beam /= np.maximum(np.linalg.norm(beam, axis=1, keepdims=True), 1e-9)
        facing = beam[:, :1] * ca + beam[:, 1:] * sa  # cos of the beam's angle to the normal
        return (
            (dist <= slack * p.point_gate_m)
            & inside
            & (facing >= math.cos(math.radians(p.max_incidence_deg)))
        )

    def _segment(
        self,
        q: np.ndarray,
        world: np.ndarray,
        frame: Keyframe,
        smoother: Smoother,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
    ) -> int | None:
        """The wall unexplained points ``q`` (keyframe frame) are a segment of: a known one
        seen again or a new one; None if they are no segment."""
        p = self.params
        try:
            fit = fit_line(q, p.point_sigma_m)
        except LineFitError:
            return None
        if fit.rms_m > p.wall_max_residual_m or fit.length_m < p.wall_min_length_m:
            return None
        x, y, th = frame.pose
        aw = wrap_angle(fit.alpha + th)
        rw = fit.rho + x * math.cos(aw) + y * math.sin(aw)
        ends = compose(frame.pose, np.array([[*fit.start, 0.0], [*fit.end, 0.0]]))[:, :2]
        j = self._associate_segment(aw, ends, frame.odometry_m, smoother)
        if j is not None:
            return j
        w = self._walls
        j = len(w.lines)
        w.lines.append(np.array([rw, aw]))
        t = world @ np.array([-math.sin(aw), math.cos(aw)])
        w.t_min.append(float(t.min()))
        w.t_max.append(float(t.max()))
        w.seen_at_m.append(frame.odometry_m)
        w.hits.append(0)
        w.born_at_m.append(frame.odometry_m)
        w.gap_m.append((-math.inf, -math.inf))
        w.twin.append(-1)
        values.insert(L(j), np.array([rw, aw]))
        self._square(j, aw, smoother, graph)
        return j

    def _square(
        self, j: int, aw: float, smoother: Smoother, graph: gtsam.NonlinearFactorGraph
    ) -> None:
        """Tie new wall j (normal angle ``aw`` [rad]) to the first wall's direction or a
        right angle to it, if it is within ``square_gate_deg`` of one (module docstring)."""
        p = self.params
        if j == 0 or p.square_sigma_deg <= 0.0:
            return
        d = float(wrap_angle(aw - smoother.estimate_vector(L(0))[1]))
        turns = round(d / (math.pi / 2))
        if abs(d - turns * math.pi / 2) > math.radians(p.square_gate_deg):
            return
        noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Cauchy.Create(p.cauchy_k),
            gtsam.noiseModel.Isotropic.Sigma(1, math.radians(p.square_sigma_deg)),
        )
        graph.add(gtsam.CustomFactor(noise, [L(0), L(j)], _square_error(turns * math.pi / 2)))

    def _associate_segment(
        self, aw: float, ends: np.ndarray, odometry_m: float, smoother: Smoother
    ) -> int | None:
        """The known wall the world-frame segment (normal angle ``aw``, end points ``ends``
        (2, 2)), seen ``odometry_m`` [m] into the run, lies on, or None: the nearest passing
        the segment gates, the offset's narrowed for walls seen lately
        (:meth:`_offset_gates`)."""
        w = self._walls
        if not w.lines:
            return None
        t_min, t_max = np.array(w.t_min), np.array(w.t_max)
        p = self.params
        gates = (p.assoc_angle_deg, self._offset_gates(odometry_m), p.assoc_gap_m)
        near = self._segment_gates(np.array(w.lines), t_min, t_max, aw, ends, COARSE_SLACK, gates)
        cand = np.flatnonzero(near)
        if cand.size == 0:
            return None
        lines = self._refresh(cand, smoother)
        gates = (gates[0], gates[1][cand], gates[2])
        ok = self._segment_gates(lines, t_min[cand], t_max[cand], aw, ends, 1.0, gates)
        if not ok.any():
            return None
        return _nearest_line(cand, lines, ok, ends)

    def _offset_gates(self, odometry_m: float) -> np.ndarray:
        """(M,) the offset gate [m] of each wall for a segment seen ``odometry_m`` [m] into
        the run: ``min(assoc_offset_m, assoc_offset_min_m + assoc_offset_per_m d)``, ``d``
        the distance driven since the wall was last seen [m]. The pose has drifted little
        from a wall seen a metre ago, so a segment a door recess or a cabinet front off it
        (decimetres) is another surface, not that wall: fused with it, it tilts the wall's
        line and with it every pose that sees the wall (development random:1016, a wall
        begun on a door 0.13 m deep: 4 degrees)."""
        p = self.params
        since = np.maximum(odometry_m - np.array(self._walls.seen_at_m), 0.0)
        return np.minimum(p.assoc_offset_m, p.assoc_offset_min_m + p.assoc_offset_per_m * since)

    def _segment_gates(
        self,
        lines: np.ndarray,
        t_min: np.ndarray,
        t_max: np.ndarray,
        aw: float,
        ends: np.ndarray,
        slack: float,
        gates: tuple[float, float | np.ndarray, float],
    ) -> np.ndarray:
        """(M,): the segment may be wall j (``gates``: angle [deg], offset [m], one or
        per wall, gap [m]), each gate x ``slack``."""
        angle_deg, offset_m, gap_m = gates
        rho, a = lines[:, 0], lines[:, 1]
        angle = np.abs(wrap_angle(aw - a))
        ca, sa = np.cos(a), np.sin(a)
        mid = ends.mean(axis=0)
        off = np.abs(mid[0] * ca + mid[1] * sa - rho)
        te = ends[:, :1] * -sa + ends[:, 1:] * ca  # (2, M) along each wall
        gap = np.maximum(te.min(axis=0) - t_max, t_min - te.max(axis=0))
        return (
            (angle <= slack * math.radians(angle_deg))
            & (off <= slack * offset_m)
            & (gap <= slack * gap_m)
        )


def make_smoother(
    params: SmootherParams, ekf: FilterParams, drive: DriveLayout, slam: SlamParams | None = None
) -> Smoother:
    """A smoother with the heading, distance (NorthStar x/y, with ``slam``'s sensor map and
    visit limits, default ``SlamParams()``), wall and edge
    (:mod:`server.core.estimation.smoother_edges`) sources."""
    sources = [
        HeadingSource(params, ekf),
        DistanceSource(slam or SlamParams()),
        WallLineSource(params),
        EdgeSource(params),
    ]
    return Smoother(params, ekf, drive, sources)
