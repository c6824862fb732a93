"""EKF-SLAM with wall lines as landmarks (EKF mode ``slam``): walls correct the drift.

State ``s = (x, y, theta, kappa, s_turn, s_fwd, rho_1, alpha_1, ..., rho_M, alpha_M)``: the
robot pose [m, m, rad], the odometry's heading drift per metre driven ``kappa`` [rad/m],
its turn scale error ``s_turn`` [-] (a true turn is ``(1 + s_turn)`` times the odometry's),
its forward scale error ``s_fwd`` [-] (a true forward distance is ``(1 + s_fwd)`` times the
odometry's) and M walls as infinite lines in Hessian normal form in the world frame,
``X cos(alpha_j) + Y sin(alpha_j) = rho_j`` (rho may be negative: no re-normalisation, so a
line through the origin stays smooth). ``P`` is the full (6 + 2M) covariance
(``WALL_OFFSET`` = 6 entries before the walls).

Why kappa: unequal wheel radii make odometry curve (a heading error growing with distance,
mrad per metre). Before the first wall exists (it needs ``init_min_length_m`` of points)
the heading drifts unobserved, and the walls inherit that angle; walls alone observe only
theta - alpha, never absolute heading. With kappa in the state, the early drift is
correlated with kappa, the walls later measure the drift rate, and the update of kappa
carries the correction back into the walls' angles. Prior ``kappa ~ N(0, drift_std^2)``,
random walk ``drift_walk^2`` per metre.

Why s_turn: omni-wheel odometry misjudges turns by percent (roller slip, wheel radius,
the wheels' distance from the centre), and the error is systematic: a 180 deg turn at the
end of a corridor with a 4 % scale error turns the robot 7 deg further than the odometry
says, far more than the white wheel noise Q allows. A filter that knows only Q is sure of
its heading after the turn, so the walls seen next are moved to fit it (or rejected)
instead of turning the robot. With s_turn the heading's variance grows with the angle
turned, the walls swept during the turn and those seen after it correct the heading, and
their update learns the scale for the next turn. Prior ``s_turn ~ N(0, turn_scale_std^2)``.

Why s_fwd: the scan plane is perpendicular to travel, so the walls never see how far the
robot went; a forward scale error of 2 % stretches the map by 2 % along the track. The
NorthStar's x/y within a projector's reach do see it
(:class:`server.core.estimation.distance_scale.DistanceScaleWindow` turns one visit into a
measurement of the ratio true / estimated distance, :meth:`WallSlamEKF.correct_distance_scale`
fuses it). With s_fwd in the prediction, the state's covariance with s_fwd grows with the
distance driven along each direction, so that update moves the pose (and the walls seen on
the way) back along the track by the whole accumulated stretch. Prior ``s_fwd ~ N(0,
distance_scale_std^2)``, given at the first distance measurement
(:meth:`WallSlamEKF._activate_distance_scale`: until then s_fwd is dormant, its variance 0,
and the filter keeps only the state's sensitivity to it), and s_fwd is a consider state of
every other update (:meth:`WallSlamEKF._scalar_update`): walls and headings never change it.

Prediction — the pose EKF's (:class:`server.core.estimation.ekf.PoseEKF`, from
:mod:`server.core.kinematics`)
plus the drift and the turn scales; with ``ds = |(v_x, v_y)| dt``, ``dphi = omega dt`` (the
odometry's turn), ``d(u) = (dx/dm u/2, dy/dm u/2, u)`` (``dx/dm``, ``dy/dm`` the third
column of A_x: the effect of the mid-point heading) and ``f_x = v_x dt (cos m, sin m, 0)``
the odometry's forward step at the mid-point heading ``m = theta + dphi / 2``::

    pose- = f(pose, u, dt) + kappa d(ds) + s_turn d(dphi) + s_fwd f_x
    F = [[A_x, d(ds), d(dphi), f_x], [0, I_3]]              on (pose, kappa, s_turn, s_fwd)
    P_aa- = F P_aa F^T + [A_u Q' A_u^T, 0; 0, diag(drift_walk^2 ds, 0, 0)],   P_al- = F P_al

walls do not move. ``Q' = q_scale Q`` with Q the pose EKF's: there Q must also cover the
systematic curvature as if it were white noise; here kappa models it, and a Q that large
would hide the drift rate from kappa (the walls could not tell a constant drift from a
random walk). With ``drift_std = turn_scale_std = distance_scale_std = 0`` and ``q_scale = 1``
this is exactly the pose EKF.

Heading correction — the NorthStar heading with ``H = (0, 0, 1, 0, ...)``, the residual
wrapped and gated as in the pose EKF, but with variance ``r_theta * heading_r_scale``: the
NorthStar's heading error is a bias that changes over metres (thesis: mean -6.8 deg), so
readings at 10 Hz are far from independent; fused at face value they would turn the
robot and every wall with it (only theta - alpha is observable from the walls).

Wall observation — each scan's wall-base point of a side, ``p = (p_x, p_y)`` in the robot
frame, is a point-to-line pseudo-measurement ``z = 0`` of::

    w = (x, y) + R(theta) p                         (the point in the world)
    h_j(s) = w . n(alpha_j) - rho_j,  n = (cos alpha_j, sin alpha_j)     [m]
    H_j = [cos a, sin a, n . R'(theta) p | -1, -w . (-sin a, cos a)]   (pose | wall j)
    S_j = H_j P H_j^T + sigma_p^2

Data association: the wall with the smallest Mahalanobis distance ``h_j^2 / S_j`` below
``gate_chi2`` whose known extent (along the line, plus ``extent_margin_m``) contains the
point and whose normal the beam (from the robot centre towards p) meets within
``max_incidence_deg`` — near a corner a point of the next wall is close to the previous
wall's line, but its beam runs along that line, so it cannot be on it. The update is the
scalar EKF update ``K = P H^T / S``, ``s += K (0 - h)``, ``P -= K S K^T`` (symmetrised).

New walls: points no wall explains are buffered per side (world frame, with the pose at
their time). When the shortest recent run of at least ``init_points`` buffered points that
spans ``init_min_length_m`` lies on a TLS line (:func:`server.core.landmarks.line_fit.fit_line`)
with
every residual within ``init_max_residual_m``, the line is added to the state with its
correlation to the pose: with the line in the current robot frame ``L_r = (rho - x cos a - y sin a,
a - theta)`` and ``L = g(pose, L_r)``, ``G_x = dL/dpose = [[cos a, sin a, -x sin a +
y cos a], [0, 0, 1]]``::

    P_LL = G_x P_rr G_x^T + C_fit,    P_L,· = G_x P_r,·

If it is an existing wall seen again (a wall beyond a gap, or the first wall at the end of
a loop: see :meth:`WallSlamEKF._same_wall` for the test), the constraint
``L_new - L_j = 0`` is applied as an EKF update (this is the loop closure: it pulls the
pose back) and L_new is dropped.

Walls that grow into each other: at the end of a loop the last corridor's walls usually
start metres before the first corridor's (the robot comes round the last corner), so when
their lines start no known wall is near and they become walls of their own; they then grow
along the first corridor's walls. Each time a wall's extent has grown by
``_REGROW_STEP_M`` it is tested again against the walls near its ends, by the Mahalanobis
gate alone (:meth:`WallSlamEKF._same_wall` with ``loose=False``): on the difference of the
two lines, whose covariance holds the robot's uncertainty through both walls' correlation
with the pose, ``d^T C_d^-1 d <= gate_chi2``, with the gap and angle limits of the start's
test, against walls last seen at least ``reobserve_after_m`` of driving ago. A pair that
passes is fused as above (the constraint, then the younger wall is dropped): the loop
closes as the duplicate grows.
"""

from __future__ import annotations

import functools
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from drivers.angles import wrap_angle
from drivers.omnidrive import DriveLayout
from server.core.estimation.pose_filter import (
    INITIAL_STD,
    PoseFilter,
    checked_input,
    symmetrized,
    wheel_variances,
)
from server.core.kinematics import linearized
from server.core.landmarks.line_fit import LineFit, LineFitError, fit_line
from server.core.landmarks.wall_base import LEFT, RIGHT
from server.core.params import FilterParams, SlamParams

_SIDE_NAMES = {LEFT: "left", RIGHT: "right"}
#: Unexplained points kept per side for starting walls.
_BUFFER_POINTS = 400
#: Index of the forward scale error s_fwd in the state.
S_FWD = 5
#: State entries before the walls: the pose (x, y, theta), the heading drift kappa, the
#: turn scale error s_turn and the forward scale error s_fwd.
WALL_OFFSET = 6
#: Up to this many walls, :meth:`WallSlamEKF._associate` tests each in Python; beyond,
#: numpy first picks those whose extent holds the point.
_FEW_WALLS = 32
#: A wall is tested again against the walls near its ends each time its extent has grown
#: this much [m] (:meth:`WallSlamEKF._regrown`): at the robot's 0.2-0.4 m/s once every
#: second or so per wall growing, soon after its end comes within ``reobserve_gap_m`` of
#: another's.
_REGROW_STEP_M = 0.25
#: The identity on (pose, kappa, s_turn, s_fwd): the prediction's F starts as a copy.
_IDENTITY = np.eye(WALL_OFFSET)
_IDENTITY.flags.writeable = False
#: A point's match with wall j (:meth:`WallSlamEKF._associate`): j, its signed distance
#: h_j [m], the innovation variance S_j [m^2], the Jacobian H_j on (x, y, theta, rho_j,
#: alpha_j) and its position t_j [m] along the wall.
WallMatch = tuple[int, float, float, tuple[float, float, float, float, float], float]


@functools.cache
def _point_blocks(m: int) -> tuple[np.ndarray, np.ndarray]:
    """The state indices (M, 5) of a point's Jacobian against each of M walls, (x, y, theta,
    rho_j, alpha_j), and the flat index (M, 5, 5) of their blocks of the (n, n) P, n = 6 +
    2M (``P.take(flat[j])``: ``P[rows, cols]`` at a fraction of its cost). Cached per M: the
    same few arrays at every point."""
    idx = np.empty((m, 5), dtype=np.intp)
    idx[:, :3] = np.arange(3)
    idx[:, 3] = WALL_OFFSET + 2 * np.arange(m)
    idx[:, 4] = idx[:, 3] + 1
    flat = idx[:, :, None] * (WALL_OFFSET + 2 * m) + idx[:, None, :]
    return idx, flat


@functools.cache
def _angle_entries(m: int) -> np.ndarray:
    """The state indices of its angles with M walls: theta and each alpha_j (cached per M:
    one wrap of them all after every update)."""
    return np.concatenate([[2], WALL_OFFSET + 1 + 2 * np.arange(m)])


#: The sparse H of a measurement of one state entry: its index and 1.
_UNIT = np.array([1.0])
_X, _Y, _THETA, _S_FWD = (np.array([i]) for i in (0, 1, 2, S_FWD))


class SlamError(ValueError):
    """Raised for malformed SLAM input (shapes, side codes)."""


@dataclass
class WallTrack:
    """Bookkeeping of one wall in the state: its hit count, the sum of squared innovations
    of its hits [m^2], the sides that saw it, the distance driven [m] when it was last
    seen and its length [m] when it was last tested against the other walls (its extent is
    in :attr:`WallSlamEKF._extent`)."""

    hits: int
    ssr: float
    sides: set[int]
    seen_m: float
    tested_m: float


@dataclass
class WallEstimate:
    """A wall as the filter holds it: line, 2x2 covariance, end points [m] (world), hits,
    RMS innovation of its hits [m] and the sides ("left", "right") that saw it."""

    rho: float
    alpha: float
    cov: np.ndarray
    start: np.ndarray
    end: np.ndarray
    hits: int
    rms_m: float
    sides: tuple[str, ...]


@dataclass
class ObservationStats:
    """Wall-base points buffered (no wall explained them), walls seen again when their
    line started, and walls fused with another as they grew into it."""

    buffered: int = 0
    walls_reobserved: int = 0
    walls_merged: int = 0


class WallSlamEKF(PoseFilter):
    """EKF-SLAM on (pose, walls); the pose EKF's interface plus :meth:`observe_wall_base`."""

    def __init__(
        self,
        params: FilterParams,
        drive: DriveLayout,
        initial: tuple[float, float, float] = (0.0, 0.0, 0.0),
        initial_std: tuple[float, float, float] = INITIAL_STD,
        slam: SlamParams | None = None,
    ) -> None:
        super().__init__(params, drive)
        self.slam = slam or SlamParams()
        self._s = np.concatenate([np.asarray(initial, dtype=float), [0.0, 0.0, 0.0]])
        sp = self.slam
        std = np.concatenate(
            [
                np.asarray(initial_std, dtype=float),
                [sp.drift_std, sp.turn_scale_std, 0.0],
            ]
        )
        self._P = np.diag(np.square(std))
        self._tracks: list[WallTrack] = []
        #: the walls' extents (M, 2): t_min, t_max [m], positions along the direction
        #: (-sin alpha, cos alpha) (one array: every point is tested against all of them)
        self._extent = np.empty((0, 2))
        self._buffers: dict[int, deque[tuple[float, float, int]]] = {
            LEFT: deque(maxlen=_BUFFER_POINTS),
            RIGHT: deque(maxlen=_BUFFER_POINTS),
        }
        self._n_obs = 0
        #: d state / d s_fwd while s_fwd is dormant (see :meth:`_activate_distance_scale`)
        self._scale_sensitivity: np.ndarray | None = np.eye(WALL_OFFSET)[S_FWD]
        self._driven_m = 0.0
        self.observation_stats = ObservationStats()

    # -- the pose EKF's interface ---------------------------------------------------------
    @property
    def _x(self) -> np.ndarray:
        return self._s

    @property
    def _p(self) -> np.ndarray:
        return self._P

    @property
    def full_state(self) -> np.ndarray:
        """The whole state (6 + 2M,): pose, kappa, s_turn, s_fwd, walls; a copy."""
        return self._s.copy()

    @property
    def full_covariance(self) -> np.ndarray:
        """The whole covariance (6 + 2M, 6 + 2M), a copy."""
        return self._P.copy()

    def set_params(self, params: FilterParams, slam: SlamParams | None = None) -> None:
        """Apply new Q, R, gate (and SLAM parameters) from the next step on."""
        super().set_params(params)
        if slam is not None:
            self.slam = slam

    def predict(self, wheels: np.ndarray, dt: float) -> None:
        """Propagate the pose by wheel speeds ``wheels`` [rad/s] held for ``dt`` [s]."""
        wheels = checked_input(wheels, dt)
        if wheels is None:
            return
        pose = self._s[:3]
        th, kappa, s_turn, s_fwd = self._s[2:WALL_OFFSET].tolist()
        pose_f, a_x, a_u = linearized(pose, wheels, dt, self.drive)  # f(pose, u), A_x, A_u
        q = self.slam.q_scale * wheel_variances(self.params, wheels)  # Q' = diag(q)
        vx, vy, omega = self.drive.wheels_to_body(wheels).tolist()
        ds = math.hypot(vx, vy) * dt  # distance driven [m]
        self._driven_m += ds
        # drift and turn scale to first order: theta += kappa ds + s_turn dphi, so the
        # mid-point heading turns by half that and (x, y) move by (dx/dm, dy/dm) times it
        # (three-element columns as Python floats: numpy's per-call cost would dominate)
        dphi = omega * dt  # the odometry's turn [rad]
        dx_dm, dy_dm = a_x[:2, 2].tolist()
        d_kappa = (0.5 * ds * dx_dm, 0.5 * ds * dy_dm, ds)
        d_turn = (0.5 * dphi * dx_dm, 0.5 * dphi * dy_dm, dphi)
        m = th + 0.5 * dphi
        d_fwd = (vx * dt * math.cos(m), vx * dt * math.sin(m), 0.0)
        mx, my, mth = pose_f.tolist()
        self._s[:3] = (
            mx + kappa * d_kappa[0] + s_turn * d_turn[0] + s_fwd * d_fwd[0],
            my + kappa * d_kappa[1] + s_turn * d_turn[1] + s_fwd * d_fwd[1],
            wrap_angle(mth + kappa * d_kappa[2] + s_turn * d_turn[2] + s_fwd * d_fwd[2]),
        )
        f = _IDENTITY.copy()  # np.eye's Python wrapper costs more than the copy
        f[:3, :3] = a_x
        f[:3, 3:] = [*zip(d_kappa, d_turn, d_fwd, strict=True)]  # columns kappa, s_turn, s_fwd
        # np.dot rather than @: the same products, without matmul's per-call cost (which
        # dominates for these 6x6 and 3x3 ones)
        u = self._scale_sensitivity
        if u is not None:
            u[:WALL_OFFSET] = np.dot(f, u[:WALL_OFFSET])
        P = self._P
        P[:WALL_OFFSET, :WALL_OFFSET] = np.dot(np.dot(f, P[:WALL_OFFSET, :WALL_OFFSET]), f.T)
        P[:3, :3] += np.dot(a_u * q, a_u.T)  # A_u Q' A_u^T, Q' diagonal: A_u Q' scales columns
        P[3, 3] += self.slam.drift_walk**2 * ds
        if P.shape[0] > WALL_OFFSET:
            P[:WALL_OFFSET, WALL_OFFSET:] = np.dot(f, P[:WALL_OFFSET, WALL_OFFSET:])
            P[WALL_OFFSET:, :WALL_OFFSET] = P[:WALL_OFFSET, WALL_OFFSET:].T
        # P_al and P_la are exact transposes and the walls' block did not change: only P_aa
        # needs symmetrizing (the same numbers as symmetrizing all of P, without its n^2)
        P[:WALL_OFFSET, :WALL_OFFSET] = symmetrized(P[:WALL_OFFSET, :WALL_OFFSET])

    def _heading_variance(self) -> float:
        """r_theta * heading_r_scale [rad^2] (the module docstring says why)."""
        return self.params.r_theta * self.slam.heading_r_scale

    def _update_heading(self, theta: float, nu: float, r: float) -> None:
        self._scalar_update(_THETA, _UNIT, nu, r)

    def correct_pose(self, x: float, y: float, theta: float | None) -> bool:
        """The ``thesis`` correction z = (x, y[, theta]), H = I, applied row by row."""
        if not (math.isfinite(x) and math.isfinite(y)):
            return False
        p = self.params
        self._scalar_update(_X, _UNIT, x - self._s[0], p.r_x)
        self._scalar_update(_Y, _UNIT, y - self._s[1], p.r_y)
        if theta is None:
            return False
        return self.correct_heading(theta)

    @property
    def distance_scale_active(self) -> bool:
        """Whether s_fwd has its prior (the first distance measurement woke it)."""
        return self._scale_sensitivity is None

    def _activate_distance_scale(self) -> None:
        """Give s_fwd its prior ``v = distance_scale_std^2`` now, with the covariance it
        would have had from the start to first order: ``P += v u u^T``, with ``u = d state
        / d s_fwd`` the sensitivity of the whole state to s_fwd, kept from ``u = e_s_fwd``
        on while s_fwd is dormant::

            prediction   u_a <- F u_a          (so the pose's part gains f_x per step)
            new wall     u_L = G_x u_pose      (the wall inherits the pose's)
            update       u <- u - K (H u)      (a wall or heading update's gain K)

        Until then s_fwd has variance 0: a filter that carried its growing along-track
        variance through a run before any NorthStar distance (or in a building without
        one) would let each oblique wall point near a corner pull the pose along the track
        (measured: along-track p90 0.37 -> 0.45 m on random:1000, which has no NorthStar).
        """
        u = self._scale_sensitivity
        if u is None:
            return
        self._scale_sensitivity = None
        self._P = symmetrized(self._P + self.slam.distance_scale_std**2 * np.outer(u, u))

    def correct_distance_scale(self, ratio: float, variance: float) -> bool:
        """Fuse a measured ratio of true to estimated distance over a stretch driven.

        ``ratio`` [-] = true / estimated distance, of variance ``variance`` [-]
        (:class:`server.core.estimation.distance_scale.DistanceScaleWindow`). The estimate
        was integrated with this filter's ``s_fwd``, so ``ratio = (1 + s_true) / (1 +
        s_fwd)`` and the measurement of s_fwd is::

            z = ratio (1 + s_fwd) - 1,   R = variance (1 + s_fwd)^2,   H = e_s_fwd

        gated by ``z - s_fwd`` against ``gate_chi2`` (on S = P_ss + R). Returns whether it
        was applied.
        """
        if not (math.isfinite(ratio) and math.isfinite(variance) and variance > 0.0):
            return False
        self._activate_distance_scale()
        s = float(self._s[S_FWD])
        z = ratio * (1.0 + s) - 1.0
        r = variance * (1.0 + s) ** 2
        nu = z - s
        if nu * nu / (self._P[S_FWD, S_FWD] + r) > self.slam.gate_chi2:
            return False
        self._scalar_update(_S_FWD, _UNIT, nu, r, estimate_scale=True)
        return True

    # -- walls -----------------------------------------------------------------------------
    @property
    def n_walls(self) -> int:
        """Walls in the state."""
        return len(self._tracks)

    def walls(self) -> list[WallEstimate]:
        """The walls as the filter currently holds them (world frame)."""
        out = []
        for j, tr in enumerate(self._tracks):
            i = WALL_OFFSET + 2 * j
            rho, alpha = self._s[i], self._s[i + 1]
            nrm = np.array([math.cos(alpha), math.sin(alpha)])
            tan = np.array([-nrm[1], nrm[0]])
            out.append(
                WallEstimate(
                    float(rho),
                    float(alpha),
                    self._P[i : i + 2, i : i + 2].copy(),
                    rho * nrm + self._extent[j, 0] * tan,
                    rho * nrm + self._extent[j, 1] * tan,
                    tr.hits,
                    math.sqrt(tr.ssr / tr.hits),
                    tuple(_SIDE_NAMES[c] for c in sorted(tr.sides, reverse=True)),
                )
            )
        return out

    def observe_wall_base(
        self, points_robot: np.ndarray, sides: np.ndarray, poses: np.ndarray | None = None
    ) -> int:
        """Correct with one scan's wall-base points (k x 2, robot frame [m]), ``sides`` (k,)
        1 left / -1 right. Returns how many points corrected the state.

        ``poses`` (k x 3), optional: the estimated poses at each point's time (the
        pipeline's trajectory interpolated to :attr:`WallBaseSample.times`). A point is then
        first moved into the robot frame of the current state by the relative motion
        ``current ⊖ pose`` — the scan's beams are older than the latest odometry, and while
        turning at 1 rad/s a 0.1 s lag would tilt every observation by 0.1 rad.
        """
        pts = np.asarray(points_robot, dtype=float).reshape(-1, 2)
        sides = np.asarray(sides).reshape(-1)
        if sides.shape[0] != pts.shape[0]:
            raise SlamError(f"{pts.shape[0]} points but {sides.shape[0]} side codes")
        codes = sides.tolist()
        if not set(codes) <= {LEFT, RIGHT}:
            raise SlamError("side codes must be 1 (left) or -1 (right)")
        if poses is not None:
            poses = np.asarray(poses, dtype=float).reshape(-1, 3)
            if poses.shape[0] != pts.shape[0]:
                raise SlamError(f"{pts.shape[0]} points but {poses.shape[0]} poses")
            pts = relative_to(pts, poses, self._s[:3])
        used = 0
        for (px, py), code in zip(pts.tolist(), codes, strict=True):
            if not (math.isfinite(px) and math.isfinite(py)):
                continue
            self._n_obs += 1
            found = self._associate(px, py)
            if found is not None:
                self._update_wall(found, code)
                used += 1
            else:
                wx, wy = self._to_world(px, py)
                self._buffers[code].append((wx, wy, self._n_obs))
                self.observation_stats.buffered += 1
                used += self._try_new_wall(code)
        return used

    # -- internals -------------------------------------------------------------------------
    def _to_world(self, px: float, py: float) -> tuple[float, float]:
        x, y, th = self._s[:3].tolist()
        c, s = math.cos(th), math.sin(th)
        return x + c * px - s * py, y + s * px + c * py

    def _associate(self, px: float, py: float) -> WallMatch | None:
        """The wall this robot-frame point belongs to (see the module docstring) and the
        point's prediction against it, or None.

        Wall by wall in Python floats (one point per side per scan against the few walls of
        the state: numpy's per-call cost on arrays of M would be most of the work). With
        ``w`` the point in the world and ``beam`` the world direction from the robot centre
        towards it, the tests that need no covariance come first::

            t_j = w . (-sin a_j, cos a_j)  in [t_min_j - extent_margin_m, t_max_j + extent_margin_m]
            |cos(beam - a_j)| >= cos(max_incidence_deg)

        then ``h_j = w . n_j - rho_j``, ``S_j = H_j P_j H_j^T + sigma_p^2`` (``P_j`` the
        5x5 block of P on H_j's entries; the 25 terms ``H_a P_ab H_b`` summed row by row
        from 0, the order of numpy's ``einsum``) and the gate ``h_j^2 / S_j <= gate_chi2``.
        The smallest ``h_j^2 / S_j`` wins, the first wall on a tie.
        """
        if not self._tracks:
            return None
        sp = self.slam
        s = self._s.tolist()
        th = s[2]
        c, sn = math.cos(th), math.sin(th)
        wx, wy = self._to_world(px, py)
        dwx, dwy = -sn * px - c * py, c * px - sn * py  # d w / d theta
        beam = math.atan2(py, px) + th if math.hypot(px, py) > 0.0 else None
        cos_min = math.cos(math.radians(sp.max_incidence_deg))
        margin = sp.extent_margin_m
        m = len(self._tracks)
        flat = _point_blocks(m)[1]
        extent = self._extent.tolist()
        best: WallMatch | None = None
        best_d2 = math.inf
        for j in range(m) if m <= _FEW_WALLS else self._walls_along(wx, wy, margin):
            (t_min, t_max), rho, a = extent[j], s[WALL_OFFSET + 2 * j], s[WALL_OFFSET + 2 * j + 1]
            ca, sa = math.cos(a), math.sin(a)
            t = -wx * sa + wy * ca
            if not (t >= t_min - margin and t <= t_max + margin):
                continue
            if beam is not None and not abs(math.cos(beam - a)) >= cos_min:
                continue
            h = wx * ca + wy * sa - rho
            jac = (ca, sa, dwx * ca + dwy * sa, -1.0, t)  # [h_pose | h_wall]
            h0, h1, h2, h3, h4 = jac
            S = 0.0
            for h_a, (p0, p1, p2, p3, p4) in zip(jac, self._P.take(flat[j]).tolist(), strict=True):
                # one row of the 5x5 block: S += H_a P_ab H_b for b = 0..4, left to right
                S = (
                    S
                    + h_a * p0 * h0
                    + h_a * p1 * h1
                    + h_a * p2 * h2
                    + h_a * p3 * h3
                    + h_a * p4 * h4
                )
            S += sp.point_sigma_m**2
            d2 = h * h / S
            if d2 <= sp.gate_chi2 and d2 < best_d2:
                best, best_d2 = (j, h, S, jac, t), d2
        return best

    def _walls_along(self, wx: float, wy: float, margin: float) -> list[int]:
        """The walls whose extent, widened by ``margin`` [m] and 1 um more, holds the
        world point (wx, wy) at ``t_j = w . (-sin a_j, cos a_j)``: :meth:`_associate`'s
        first test over all walls at once, for a state of many. The extra micrometre keeps
        it a superset of that test where numpy's sine and cosine round otherwise than
        ``math``'s."""
        alpha = self._s[WALL_OFFSET + 1 :: 2]
        t = -wx * np.sin(alpha) + wy * np.cos(alpha)
        pad = margin + 1e-6
        near = (t >= self._extent[:, 0] - pad) & (t <= self._extent[:, 1] + pad)
        return near.nonzero()[0].tolist()

    def _update_wall(self, match: WallMatch, code: int) -> None:
        """Correct with the point's distance to the wall of ``match`` (from
        :meth:`_associate` on the current state)."""
        j, h, S, jac, t = match
        idx = _point_blocks(len(self._tracks))[0][j]
        self._scalar_update(idx, np.array(jac), -h, None, S)
        tr, e = self._tracks[j], self._extent[j]
        t_min, t_max = min(e.item(0), t), max(e.item(1), t)
        e[0], e[1], tr.hits = t_min, t_max, tr.hits + 1
        tr.ssr += h**2
        tr.sides.add(code)
        tr.seen_m = self._driven_m
        if t_max - t_min >= tr.tested_m + _REGROW_STEP_M:
            self._regrown(j)

    def _regrown(self, j: int) -> None:
        """Test wall j, whose extent grew, against the others by the Mahalanobis gate alone
        and fuse it with the one it is (module docstring: walls that grow into each other);
        the older wall (lower index) stays."""
        tr, e = self._tracks[j], self._extent[j]
        tr.tested_m = float(e[1] - e[0])
        other = self._same_wall(j, loose=False)
        if other is None:
            return
        self._fuse(max(j, other), min(j, other))
        self.observation_stats.walls_merged += 1

    def _scalar_update(
        self,
        idx: np.ndarray,
        hv: np.ndarray,
        nu: float,
        r: float | None,
        s: float | None = None,
        estimate_scale: bool = False,
    ) -> None:
        """x += K nu, P -= K S K^T for one scalar measurement with sparse H (idx, hv).

        Unless ``estimate_scale``, s_fwd is a *consider* state (Schmidt-Kalman): its gain
        entry is zeroed, ``K' = K`` but ``K'_s = 0``, and the Joseph form for that gain,
        ``P -= K' (P H^T)^T + (P H^T) K'^T - K' S K'^T``, keeps P the covariance of the
        state's actual error; it equals the optimal ``P -= K S K^T`` but for ``P_ss``,
        which stays. Walls and headings do not observe the forward scale (only
        the NorthStar's distances do); let them update it and the small along-track
        components of their Jacobians near corners and turns drive it by many s.d.
        """
        P = self._P
        # P[:, idx] @ hv: the gather without fancy indexing, np.dot without matmul's overhead
        pht = np.dot(P.take(idx, axis=1), hv)
        if s is None:
            s = float(np.dot(hv, pht[idx])) + float(r)
        k = pht / s
        p_ss = P.item(S_FWD, S_FWD)
        # K S K^T = (P H^T)(P H^T)^T / S, formed so that P stays exactly symmetric (it is
        # before: no symmetrizing copy of the whole P at every point)
        P -= np.multiply.outer(pht, pht) / s
        if not estimate_scale:
            # the consider form differs from the optimal one in P_ss alone: it stays
            P[S_FWD, S_FWD] = p_ss
            k[S_FWD] = 0.0
            u = self._scale_sensitivity
            if u is not None:
                u -= k * float(np.dot(hv, u.take(idx)))
        self._s += k * nu
        angles = _angle_entries(len(self._tracks))  # theta and the walls' alpha
        self._s[angles] = wrap_angle(self._s.take(angles))

    def _try_new_wall(self, code: int) -> int:
        """Start (or re-find) a wall from the side's buffer; returns points that corrected."""
        sp = self.slam
        buf = self._buffers[code]
        if len(buf) < sp.init_points:
            return 0
        arr = np.array(buf)
        # the shortest recent run of >= init_points points that spans init_min_length_m
        span = np.hypot(*(arr[:, :2] - arr[-1, :2]).T)
        long_enough = np.flatnonzero(span[: len(arr) - sp.init_points + 1] >= sp.init_min_length_m)
        if long_enough.size == 0:
            return 0
        recent = arr[long_enough[-1] :]
        if recent[-1, 2] - recent[0, 2] > 4 * len(recent):
            return 0
        xy = recent[:, :2]
        try:
            fit = fit_line(xy, sp.point_sigma_m)
        except LineFitError:
            return 0
        if fit.length_m < sp.init_min_length_m:
            return 0
        if np.abs(xy @ fit.normal - fit.rho).max() > sp.init_max_residual_m:
            return 0
        buf.clear()
        new = self._add_wall(fit, code)
        old = self._same_wall(new)
        if old is None:
            if len(self._tracks) > sp.max_walls:
                self._remove_wall(new)
            return 0
        self._fuse(new, old)
        self.observation_stats.walls_reobserved += 1
        return len(xy)

    def _add_wall(self, fit: LineFit, code: int) -> int:
        """Augment the state with a fitted line, correlated with the pose; its index."""
        x, y, _ = self._s[:3]
        a = fit.alpha
        g_x = np.array([[math.cos(a), math.sin(a), -x * math.sin(a) + y * math.cos(a)], [0, 0, 1]])
        n = self._s.size
        P = np.zeros((n + 2, n + 2))
        P[:n, :n] = self._P
        cross = g_x @ self._P[:3, :]
        P[n:, :n] = cross
        P[:n, n:] = cross.T
        P[n:, n:] = g_x @ self._P[:3, :3] @ g_x.T + fit.cov
        self._P = P
        self._s = np.concatenate([self._s, [fit.rho, fit.alpha]])
        if self._scale_sensitivity is not None:
            u = self._scale_sensitivity
            self._scale_sensitivity = np.concatenate([u, g_x @ u[:3]])
        d = fit.direction
        t0, t1 = sorted((float(fit.start @ d), float(fit.end @ d)))
        self._extent = np.concatenate([self._extent, [[t0, t1]]])
        self._tracks.append(
            WallTrack(
                fit.n_points,
                fit.rms_m**2 * fit.n_points,
                {code},
                self._driven_m,
                float(t1 - t0),
            )
        )
        self._P = symmetrized(self._P)
        return len(self._tracks) - 1

    def _flip_to_match(self, j: int, ref: int) -> None:
        """Re-express wall j as (-rho, alpha + pi) if its normal opposes wall ref's."""
        i, k = WALL_OFFSET + 2 * j, WALL_OFFSET + 2 * ref
        if math.cos(self._s[i + 1] - self._s[k + 1]) >= 0.0:
            return
        self._s[i] = -self._s[i]
        self._s[i + 1] = wrap_angle(self._s[i + 1] + math.pi)
        self._P[i, :] *= -1.0
        self._P[:, i] *= -1.0
        if self._scale_sensitivity is not None:
            self._scale_sensitivity[i] *= -1.0
        self._extent[j] = -self._extent[j, ::-1]

    def _difference(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Line difference L_a - L_b (angle wrapped), its covariance and the state indices."""
        ia, ib = WALL_OFFSET + 2 * a, WALL_OFFSET + 2 * b
        idx = np.array([ia, ia + 1, ib, ib + 1])
        d = self._s[[ia, ia + 1]] - self._s[[ib, ib + 1]]
        d[1] = wrap_angle(d[1])
        D = np.array([[1.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, -1.0]])
        return d, D @ self._P[np.ix_(idx, idx)] @ D.T, idx

    def _same_wall(self, new: int, loose: bool = True) -> int | None:
        """The existing wall that wall ``new`` is, or None.

        Candidates: walls whose extent is within ``reobserve_gap_m`` of wall new's and
        whose difference passes the Mahalanobis gate ``d^T C_d^-1 d <= gate_chi2`` or, if
        ``loose``, for a wall last seen at least ``reobserve_after_m`` of driving ago, the
        plain test |d_rho| <= reobserve_offset_m, |d_alpha| <= reobserve_angle_deg (an EKF
        that drifted for a whole loop is over-confident, and its gate alone would miss the
        start). A wall seen just now is not over-confident: a line beside it that fails the
        gate is something else (a cabinet's front or a pillar's face 0.15-0.6 m proud of the
        wall), and forcing the two together would turn the robot by the angle between their
        short fits. Not ``loose`` (a wall tested again as it grows: :meth:`_regrown`), only
        walls last seen at least ``reobserve_after_m`` ago are candidates (a loop closure:
        a short wall seen just now, a pillar's face or a recess 0.1 m beside the one the
        robot grows, can pass the gate) and the gate alone decides, within the same angle
        limit. The candidate of smallest Mahalanobis distance wins.
        """
        sp = self.slam
        best, best_d2 = None, math.inf
        max_da = math.radians(sp.reobserve_angle_deg)
        for j in self._walls_within_gap(new):
            long_ago = self._driven_m - self._tracks[j].seen_m >= sp.reobserve_after_m
            if not (loose or long_ago):
                continue
            self._flip_to_match(new, j)
            d, c, _ = self._difference(new, j)
            d2 = float(d @ np.linalg.solve(c, d))
            if loose:
                near = long_ago and abs(d[0]) <= sp.reobserve_offset_m and abs(d[1]) <= max_da
                passed = d2 <= sp.gate_chi2 or near
            else:
                passed = d2 <= sp.gate_chi2 and abs(d[1]) <= max_da
            if passed and d2 < best_d2:
                best, best_d2 = j, d2
        if best is not None:
            self._flip_to_match(new, best)
        return best

    def _walls_within_gap(self, new: int) -> list[int]:
        """The walls other than ``new`` whose extent comes within ``reobserve_gap_m`` of
        wall new's: along wall j's direction, with wall new's extent ``(t0, t1)`` taken as
        ``(-t1, -t0)`` where its normal opposes wall j's (``cos(alpha_new - alpha_j) < 0``),
        ``max(t0, t_min_j) - min(t1, t_max_j) <= reobserve_gap_m`` (all walls at once: a
        growing wall is tested every ``_REGROW_STEP_M``, against a state of up to
        ``max_walls``)."""
        alpha = self._s[WALL_OFFSET + 1 :: 2]
        t0, t1 = self._extent[new].tolist()
        same = np.cos(alpha[new] - alpha) >= 0.0
        lo, hi = np.where(same, t0, -t1), np.where(same, t1, -t0)
        gap = np.maximum(lo, self._extent[:, 0]) - np.minimum(hi, self._extent[:, 1])
        near = gap <= self.slam.reobserve_gap_m
        near[new] = False
        return near.nonzero()[0].tolist()

    def _fuse(self, new: int, old: int) -> None:
        """Constrain L_new = L_old (two scalar updates with noise 1e-6: 1 mm, 1 mrad), then
        drop L_new."""
        for row in range(2):
            d, _, idx = self._difference(new, old)
            hv = np.array([1.0, -1.0])
            sel = idx[[row, row + 2]]
            self._scalar_update(sel, hv, -float(d[row]), 1e-6)
        tn, to = self._tracks[new], self._tracks[old]
        en, eo = self._extent[new], self._extent[old]
        eo[0], eo[1] = min(eo[0], en[0]), max(eo[1], en[1])
        to.hits += tn.hits
        to.ssr += tn.ssr
        to.sides |= tn.sides
        to.seen_m = self._driven_m
        self._remove_wall(new)

    def _remove_wall(self, j: int) -> None:
        keep = np.ones(self._s.size, dtype=bool)
        keep[WALL_OFFSET + 2 * j : WALL_OFFSET + 2 + 2 * j] = False
        self._s = self._s[keep]
        self._P = self._P[np.ix_(keep, keep)]
        if self._scale_sensitivity is not None:
            self._scale_sensitivity = self._scale_sensitivity[keep]
        del self._tracks[j]
        self._extent = np.delete(self._extent, j, axis=0)


def relative_to(points: np.ndarray, poses: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Points (k x 2) seen from robot poses (k x 3), in the robot frame of ``current`` (3,).

    ``w = t_i + R(theta_i) p_i``, then ``p' = R(-theta_c) (w - t_c)`` [m].
    """
    # row by row in Python floats: a scan has one point per side, and numpy's per-call
    # cost on two-element columns is several times the arithmetic
    xc, yc, thc = np.asarray(current, dtype=float).tolist()
    cc, sc = math.cos(thc), math.sin(thc)
    out = []
    for (px, py), (x, y, th) in zip(points.tolist(), poses.tolist(), strict=True):
        c, s = math.cos(th), math.sin(th)
        wx = x + c * px - s * py - xc
        wy = y + s * px + c * py - yc
        out.append((cc * wx + sc * wy, -sc * wx + cc * wy))
    return np.array(out).reshape(-1, 2)
