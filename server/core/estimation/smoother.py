"""A factor-graph smoother over the whole run: the back end behind the real-time EKF.

The EKF (:mod:`server.core.estimation.ekf`, :mod:`server.core.estimation.slam`) estimates
the pose *now* for the navigator; it never revises the past. The smoother re-estimates
every past pose with everything seen since (gtsam, iSAM2: Kaess et al., "iSAM2:
Incremental smoothing and mapping using the Bayes tree", IJRR 2012).

Variables: keyframe poses ``X_k = (x_k, y_k, theta_k)`` (gtsam ``Pose2``, the start frame
[m, m, rad]); a keyframe begins whenever the odometry has moved ``keyframe_m`` or turned
``keyframe_deg`` since the last one. Factor sources (:class:`FactorSource`) add variables
of their own (walls: :mod:`server.core.estimation.smoother_sources`).

Factors:

- prior ``X_0 = (0, 0, 0)``, s.d. 1 mm, 1 mm, 1 mrad (the start frame is the start pose);
- odometry between ``X_{k-1}`` and ``X_k``: ``z = O_{k-1}^-1 O_k`` (``O`` the odometry
  pose in the start frame), corrected by the odometry's calibration ``c = (kappa, s_turn,
  s_dist)``, one variable for the run: the heading drift per metre driven [rad/m]
  (unequal wheel radii curve the odometry; :mod:`server.core.estimation.slam` models it
  the same way), the error of the turn's scale and of the distance's [-] (wrong radii
  overall); prior ``N(0, diag(drift_std, turn_scale_std, distance_scale_std)^2)``. Over
  ``ds`` metres the drift turns the heading by ``kappa ds`` and the translation by half
  that::

      e = (R(theta_{k-1})^T (t_k - t_{k-1}) - (1 + s_dist) R(kappa ds / 2) z_t,
           wrap(theta_k - theta_{k-1} - (1 + s_turn) z_theta - kappa ds))

  in ``X_{k-1}``'s frame, with the covariance of the pose EKF's wheel noise model (times
  ``q_scale``) propagated over the readings between them, starting from 0 at the
  identity::

      Sigma <- A_x Sigma A_x^T + A_u Q(u) A_u^T      (kinematics.jacobians, ekf.wheel_noise)

  (Jacobians in gtsam's body-frame tangent spaces: ``dr/d(v_{k-1}, w_{k-1}) = (-I, -J r)``,
  ``dr/dv_k = R(theta_k - theta_{k-1})``, ``J`` the 90-degree rotation.) Wheels slip while
  the robot turns (a body skidding outward in a curve, a spin about a point off the
  centre), which the wheel noise does not describe: each translation entry's variance
  grows by ``(turn_slip_m_per_rad * |turned|)^2``, ``|turned|`` the odometry's turn
  between the keyframes summed over readings [rad], so that a wall or an edge seen after
  a turn can move the poses past it.
- source factors: each measurement belongs to the keyframe whose interval ``[t_k,
  t_{k+1})`` holds its time ``t``; it arrives with the odometry motion ``O_k^-1 O(t)`` that
  takes it into ``X_k``'s frame. Keyframe k is *closed* (its sources emit their factors)
  once the odometry is ``close_lag_s`` past ``t_{k+1}``; later measurements of it are
  counted as late and dropped.

Every new keyframe is one iSAM2 update (new pose, its odometry factor, the factors of the
keyframes closed by then); its initial value is ``X_{k-1}``'s estimate composed with the
odometry motion. Every ``relinearize_skip`` updates iSAM2 relinearizes the variables
that moved more than ``relinearize_threshold`` since their last linearization (checking
at every update made some runs five times slower: loop_200m2 seed 7, 137 s against 23 s
of CPU, as relinearized walls re-eliminate most of the tree). Either way it can come to
rest well above the graph's optimum (the wall points' Cauchy weights stay those of an old
estimate: on fiee_corridor seed 13 an error of 2,729 against an optimum of 719, the
distance scale 1 % off). So the end of a run (:meth:`Smoother.flush`), and every
``batch_interval_m`` of travel if that is set, solves the whole graph by
Levenberg-Marquardt from iSAM2's estimate and rebuilds iSAM2 at the optimum; its cost is
some ten linearizations of every factor (about 3 s for the 30-minute corridor drive of
``benchmarks/retune.py``).

A source factor can leave the linear system ill-posed (gtsam raises "Indeterminant linear
system", e.g. a variable only one of whose directions is measured); an iSAM2 that raised
keeps the offending factors and fails again later. The smoother then drops that update's
source factors (keeping its poses, odometry factors and every new variable), rebuilds
iSAM2 from the factors that stood so far at the last linearization point, and goes on
(:attr:`SmootherStats.failed_updates`, ``dropped_factors``): mapping never stops for it.
Cholesky (iSAM2's default factorization) can refuse that rebuild too where nothing but
odometry and headings stood for a long way (a hall whose walls the laser does not reach:
no wall and no NorthStar position observes the calibration variable, which every odometry
factor touches, so what is left of its information after every pose is eliminated is its
prior, the difference of sums thousands of times larger; seen after 400 keyframes at
1 m/s); the rebuild is then done by QR, slower but numerically sound, which the smoother
keeps for the rest of the run (:attr:`SmootherStats.factorization`).

The smoothed pose at any time ``t`` (:meth:`Smoother.poses_at`): the keyframes' corrections
``C_k = X_k (+) O_k^-1`` (world <- odometry frame), linear in time between keyframes
(heading unwrapped), applied to the odometry: ``pose(t) = C(t) (+) O(t)``.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import gtsam
import numpy as np
from gtsam.symbol_shorthand import K, X

from drivers.omnidrive import DriveLayout
from server.core.estimation.ekf import wheel_noise
from server.core.kinematics import body_increment, jacobians, wrap_angle
from server.core.mapping.trajectory import TrajectoryLog
from server.core.params import FilterParams, SmootherParams

#: Prior s.d. of the first keyframe (x, y [m], theta [rad]), as the EKF's initial s.d.
PRIOR_SIGMAS = np.array([1e-3, 1e-3, 1e-3])
#: The odometry's calibration (kappa [rad/m], s_turn, s_dist), one variable for the run.
CALIBRATION = K(0)
#: Extra iSAM2 iterations after an update that closed a loop (its relinearization
#: converges over a few: the loop's poses move by decimetres).
LOOP_EXTRA_UPDATES = 3
#: Smallest variance of an odometry factor's entries (a robot at rest accumulates none).
MIN_ODOMETRY_VAR = 1e-10


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose composition ``a (+) b`` of (N, 3) or (3,) arrays (x, y, theta).

    Two single poses take the scalar path (``math``, :func:`wrap_angle`'s scalar path): the
    smoother composes one pose per odometry reading and per measurement, where numpy's calls
    cost several times the arithmetic; it gives the array path's bits (the same IEEE
    operations in the same order, ``math.cos``/``sin`` and numpy's the same here:
    ``tests/test_smoother.py`` compares them)."""
    if _single(a) and _single(b):
        ax, ay, at = (float(v) for v in a)
        bx, by, bt = (float(v) for v in b)
        c, s = math.cos(at), math.sin(at)
        return np.array([ax + c * bx - s * by, ay + s * bx + c * by, wrap_angle(at + bt)])
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack(
        [
            a[..., 0] + c * b[..., 0] - s * b[..., 1],
            a[..., 1] + s * b[..., 0] + c * b[..., 1],
            wrap_angle(a[..., 2] + b[..., 2]),
        ],
        axis=-1,
    )


def inverse(a: np.ndarray) -> np.ndarray:
    """The inverse pose ``a^-1`` of (N, 3) or (3,) arrays: ``(-R^T t, -theta)`` (a single
    pose on the scalar path, as in :func:`compose`)."""
    if _single(a):
        x, y, t = (float(v) for v in a)
        c, s = math.cos(t), math.sin(t)
        return np.array([-c * x - s * y, s * x - c * y, -t])
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack(
        [-c * a[..., 0] - s * a[..., 1], s * a[..., 0] - c * a[..., 1], -a[..., 2]], axis=-1
    )


def _single(a: np.ndarray) -> bool:
    """Whether ``a`` is one pose, a (3,) array."""
    return isinstance(a, np.ndarray) and a.shape == (3,)


def _odometry_error(rel: np.ndarray, ds: float):
    """The odometry factor's error function (module docstring), ``rel`` = (x, y, theta)
    of ``O_{k-1}^-1 O_k``, ``ds`` [m] the distance driven between the keyframes."""
    zx, zy, zt = (float(v) for v in rel)

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> np.ndarray:
        keys = this.keys()
        a, b = v.atPose2(keys[0]), v.atPose2(keys[1])
        kappa, turn, scale = (float(c) for c in v.atVector(keys[2]))
        th = a.theta()
        c, s = math.cos(th), math.sin(th)
        dx, dy = b.x() - a.x(), b.y() - a.y()
        r = (c * dx + s * dy, -s * dx + c * dy)  # b's position in a's frame
        h = 0.5 * kappa * ds
        ch, sh = math.cos(h), math.sin(h)
        rz = (ch * zx - sh * zy, sh * zx + ch * zy)  # z's translation, turned by the drift
        if H is not None:
            d = b.theta() - th
            cd, sd = math.cos(d), math.sin(d)
            f = -0.5 * ds * (1.0 + scale)  # d/dkappa of -(1 + scale) R(h) z_t = f J R(h) z_t
            H[0] = np.array([[-1.0, 0.0, r[1]], [0.0, -1.0, -r[0]], [0.0, 0.0, -1.0]])
            H[1] = np.array([[cd, -sd, 0.0], [sd, cd, 0.0], [0.0, 0.0, 1.0]])
            H[2] = np.array([[-f * rz[1], 0.0, -rz[0]], [f * rz[0], 0.0, -rz[1]], [-ds, -zt, 0.0]])
        return np.array(
            [
                r[0] - (1.0 + scale) * rz[0],
                r[1] - (1.0 + scale) * rz[1],
                wrap_angle(b.theta() - th - (1.0 + turn) * zt - kappa * ds),
            ]
        )

    return error


@dataclass(frozen=True)
class Keyframe:
    """A keyframe as a source sees it when it closes: index ``k``, gtsam ``key``, its time
    span ``[t, t_next)`` [s], the odometry distance driven in that span ``travel_m`` [m],
    the distance driven from the start to ``t`` ``odometry_m`` [m] and the current estimate
    ``pose`` (x, y, theta) in the start frame."""

    k: int
    key: int
    t: float
    t_next: float
    travel_m: float
    odometry_m: float
    pose: np.ndarray


class FactorSource(Protocol):
    """An observation source of the smoother: buffers its measurements per keyframe, turns
    a closed keyframe's into factors. A new sensor plugs in as one more of these."""

    #: The name measurements are addressed to (:meth:`Smoother.observe`).
    name: str

    def add(self, k: int, relative: np.ndarray, t: float, measurement: Any) -> None:
        """One measurement at time ``t`` [s] belonging to keyframe ``k``; ``relative``
        (3,) is the odometry motion from the keyframe to ``t`` (``O_k^-1 O(t)``)."""
        ...

    def close(
        self,
        frame: Keyframe,
        smoother: Smoother,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
    ) -> None:
        """Add the factors (and new variables with initial values) of keyframe ``frame``."""
        ...


@dataclass
class SmootherStats:
    """Keyframes, factors per source, measurements dropped, loop closures, refused
    updates."""

    keyframes: int = 0
    factors: dict[str, int] = field(default_factory=dict)
    late: int = 0
    early: int = 0
    loop_closures: int = 0
    updates: int = 0
    #: updates gtsam refused (ill-posed); their source factors were dropped
    failed_updates: int = 0
    dropped_factors: int = 0
    #: gtsam's message for the last refused update ("" if none)
    last_failure: str = ""
    #: batch solves that moved the graph to a lower error (:meth:`Smoother._solve_batch`)
    batch_solves: int = 0
    #: iSAM2's factorization: "CHOLESKY", or "QR" once Cholesky refused a rebuild
    factorization: str = "CHOLESKY"


class SmootherError(ValueError):
    """A measurement addressed to no source, or malformed input."""


class Smoother:
    """Keyframe poses in an iSAM2 factor graph; see the module docstring for the model."""

    def __init__(
        self,
        params: SmootherParams,
        ekf: FilterParams,
        drive: DriveLayout,
        sources: Sequence[FactorSource] = (),
    ) -> None:
        self.params = params
        self.ekf = ekf
        self.drive = drive
        self.stats = SmootherStats()
        self.isam = self._new_isam()
        self.odometry = TrajectoryLog()
        self._kf_t: list[float] = []
        self._kf_odo: list[np.ndarray] = []
        self._kf_dist: list[float] = []
        self._closed = 0
        self._distance = 0.0
        #: the distance driven at the last batch solve [m]
        self._batch_distance = 0.0
        self._prev: tuple[float, tuple[float, float, float]] | None = None
        self._rel_cov = np.zeros((3, 3))
        #: the odometry's turn since the last keyframe, summed over readings [rad]
        self._turned = 0.0
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        #: how many of ``_graph``'s factors are the keyframes' own (priors, odometry); the
        #: rest are the sources'
        self._own = 0
        #: factors iSAM2 holds from updates that stood (the first ones of its graph)
        self._committed = 0
        #: the keyframes' corrections as a log (t_k, C_k), rebuilt after each update
        self._correction = TrajectoryLog()
        self._estimate_dirty = False
        self._loop_closed = False
        self.sources: dict[str, FactorSource] = {}
        for src in sources:
            self.add_source(src)

    def add_source(self, source: FactorSource) -> FactorSource:
        """Register an observation source (its name must be new); returns it."""
        if source.name in self.sources:
            raise SmootherError(f"a source named {source.name!r} is already registered")
        self.sources[source.name] = source
        self.stats.factors.setdefault(source.name, 0)
        return source

    def set_params(self, params: SmootherParams, ekf: FilterParams) -> None:
        """New keyframe spacing, noise and gates from the next keyframe on (for the sources
        too that take parameters: ``set_params(params, ekf)``)."""
        self.params, self.ekf = params, ekf
        for src in self.sources.values():
            set_params = getattr(src, "set_params", None)
            if set_params is not None:
                set_params(params, ekf)

    # -- input -------------------------------------------------------------------------
    @property
    def n_keyframes(self) -> int:
        """Keyframes so far."""
        return len(self._kf_t)

    def add_odometry(self, t: float, pose: tuple[float, float, float]) -> None:
        """An odometry pose (x, y, theta) in the start frame at time ``t`` [s]; times must
        increase. Starts a keyframe when the motion since the last one is large enough."""
        pose = (float(pose[0]), float(pose[1]), float(pose[2]))
        if not all(map(math.isfinite, (t, *pose))):
            raise SmootherError(f"odometry must be finite, got t={t}, pose={pose}")
        if self._prev is not None and t <= self._prev[0]:
            return
        self.odometry.append(t, *pose)
        if self._prev is None:
            self._prev = (t, pose)
            self._new_keyframe(t, pose)
            return
        prev_t, prev = self._prev
        self._prev = (t, pose)
        self._distance += math.hypot(pose[0] - prev[0], pose[1] - prev[1])
        self._turned += abs(wrap_angle(pose[2] - prev[2]))
        self._propagate(prev, pose, t - prev_t)
        rel = compose(inverse(self._kf_odo[-1]), np.array(pose))
        p = self.params
        if math.hypot(rel[0], rel[1]) >= p.keyframe_m or abs(rel[2]) >= math.radians(
            p.keyframe_deg
        ):
            self._new_keyframe(t, pose)

    def observe(self, source: str, t: float, measurement: Any) -> bool:
        """Hand a measurement at time ``t`` [s] to the source named ``source``; False when
        no open keyframe holds ``t`` (before the first, or already closed)."""
        return self.observe_all(t, {source: measurement})

    def observe_all(self, t: float, measurements: dict[str, Any]) -> bool:
        """Hand measurements taken at one time ``t`` [s] to the sources they name (one
        keyframe look-up and odometry interpolation for them all: a wall-base point goes
        to the walls and the edges); False when no open keyframe holds ``t``."""
        srcs = [self.sources.get(name) for name in measurements]
        if None in srcs:
            unknown = [n for n, src in zip(measurements, srcs, strict=True) if src is None]
            raise SmootherError(f"no smoother source named {unknown[0]!r}: {sorted(self.sources)}")
        if not self._kf_t or t < self._kf_t[0]:
            self.stats.early += len(srcs)
            return False
        k = bisect.bisect_right(self._kf_t, t) - 1  # np.searchsorted would copy the list
        if k < self._closed:
            self.stats.late += len(srcs)
            return False
        odo_t = self.odometry.interpolate(np.array([t]))[0]
        relative = compose(inverse(self._kf_odo[k]), odo_t)
        for src, measurement in zip(srcs, measurements.values(), strict=True):
            src.add(k, relative, t, measurement)
        return True

    def flush(self) -> None:
        """End of the run: close every keyframe, update, and solve the whole graph to its
        optimum (:meth:`_solve_batch`)."""
        self._close_until(math.inf)
        self._update()
        self._solve_batch()

    # -- output ------------------------------------------------------------------------
    def poses_at(self, times: np.ndarray) -> np.ndarray:
        """Smoothed poses (N, 3) at ``times`` [s]: ``C(t) (+) O(t)`` (module docstring)."""
        times = np.asarray(times, dtype=float).reshape(-1)
        if not self._kf_t:
            raise SmootherError("the smoother has no keyframe yet")
        if times.size == 0:
            return np.zeros((0, 3))
        return compose(self.corrections().interpolate(times), self.odometry.interpolate(times))

    def trajectory(self) -> np.ndarray:
        """(N, 4) t, x, y, theta: the smoothed pose at every odometry reading."""
        t = self.odometry.array[:, 0]
        if len(t) == 0:
            return np.zeros((0, 4))
        return np.column_stack([t, self.poses_at(t)])

    def estimate_vector(self, key: int) -> np.ndarray:
        """The current estimate of a vector variable (a source's, e.g. a wall line)."""
        if self._values.exists(key):
            return np.asarray(self._values.atPoint2(key), dtype=float)
        return np.asarray(self.isam.calculateEstimatePoint2(key), dtype=float)

    def note_loop_closure(self) -> None:
        """A source saw a landmark again after a long way: count it, and iterate the next
        update further."""
        self.stats.loop_closures += 1
        self._loop_closed = True

    # -- internals ---------------------------------------------------------------------
    def corrections(self) -> TrajectoryLog:
        """The keyframes' corrections ``C_k = X_k (+) O_k^-1`` at their times t_k (module
        docstring), a log that is replaced, never changed: the same object means the same
        estimate."""
        self._refresh()
        return self._correction

    def _refresh(self) -> None:
        """Read the estimate from iSAM2 after an update, once for every later query."""
        if self._estimate_dirty:
            est = self.isam.calculateEstimate()
            odo = np.array(self._kf_odo)  # the keyframes X(0..K-1): Pose2 keys in order
            poses = gtsam.utilities.extractPose2(est).reshape(-1, 3)[: len(odo)]
            corr = compose(poses, inverse(odo))
            self._correction = TrajectoryLog.of(np.column_stack([self._kf_t[: len(odo)], corr]))
            self._estimate_dirty = False

    def _propagate(
        self, prev: tuple[float, float, float], cur: tuple[float, float, float], dt: float
    ) -> None:
        """The odometry covariance since the keyframe, one reading further (docstring)."""
        if dt <= 0.0:
            return
        rel_prev = compose(inverse(self._kf_odo[-1]), np.array(prev))
        wheels = self.drive.body_to_wheels(np.array(body_increment(prev, cur)) / dt)
        a_x, a_u = jacobians(rel_prev, wheels, dt, self.drive)
        q = self.params.q_scale * wheel_noise(self.ekf, wheels)
        self._rel_cov = a_x @ self._rel_cov @ a_x.T + a_u @ q @ a_u.T

    def _new_keyframe(self, t: float, pose: tuple[float, float, float]) -> None:
        k = len(self._kf_t)
        odo = np.array(pose)
        if k == 0:
            self._graph.add(
                gtsam.PriorFactorPose2(
                    X(0), gtsam.Pose2(0.0, 0.0, 0.0), gtsam.noiseModel.Diagonal.Sigmas(PRIOR_SIGMAS)
                )
            )
            self._values.insert(X(0), gtsam.Pose2(0.0, 0.0, 0.0))
            p = self.params
            sd = np.maximum([p.drift_std, p.turn_scale_std, p.distance_scale_std], 1e-9)
            self._graph.add(
                gtsam.PriorFactorVector(
                    CALIBRATION, np.zeros(3), gtsam.noiseModel.Diagonal.Sigmas(sd)
                )
            )
            self._values.insert(CALIBRATION, np.zeros(3))
            self._own = self._graph.size()
        else:
            rel = compose(inverse(self._kf_odo[-1]), odo)
            ds = self._distance - self._kf_dist[-1]
            slip = (self.params.turn_slip_m_per_rad * self._turned) ** 2
            cov = self._rel_cov + np.diag([slip, slip, 0.0]) + MIN_ODOMETRY_VAR * np.eye(3)
            self._graph.add(
                gtsam.CustomFactor(
                    gtsam.noiseModel.Gaussian.Covariance(0.5 * (cov + cov.T)),
                    [X(k - 1), X(k), CALIBRATION],
                    _odometry_error(rel, ds),
                )
            )
            self._own = self._graph.size()
            kappa, turn, scale = self.calibration
            c, s = math.cos(0.5 * kappa * ds), math.sin(0.5 * kappa * ds)
            z = gtsam.Pose2(
                (1.0 + scale) * (c * rel[0] - s * rel[1]),
                (1.0 + scale) * (s * rel[0] + c * rel[1]),
                (1.0 + turn) * rel[2] + kappa * ds,
            )
            self._values.insert(X(k), self._pose_estimate(k - 1).compose(z))
        self._kf_t.append(t)
        self._kf_odo.append(odo)
        self._kf_dist.append(self._distance)
        self._rel_cov = np.zeros((3, 3))
        self._turned = 0.0
        self.stats.keyframes = k + 1
        self._close_until(t - self.params.close_lag_s)
        self._update()
        interval = self.params.batch_interval_m
        if interval > 0.0 and self._distance - self._batch_distance >= interval:
            self._solve_batch()

    @property
    def calibration(self) -> np.ndarray:
        """The estimated odometry calibration (kappa [rad/m], s_turn, s_dist [-])."""
        if self._values.exists(CALIBRATION):
            return np.asarray(self._values.atVector(CALIBRATION), dtype=float)
        return np.asarray(self.isam.calculateEstimateVector(CALIBRATION), dtype=float)

    def _pose_estimate(self, k: int) -> gtsam.Pose2:
        if self._values.exists(X(k)):
            return self._values.atPose2(X(k))
        return self.isam.calculateEstimatePose2(X(k))

    def _close_until(self, t: float) -> None:
        """Close every keyframe whose successor began at or before ``t`` (at the end of a
        run, ``t = inf``, the last one too)."""
        n = len(self._kf_t)
        while self._closed < n:
            k = self._closed
            t_next = self._kf_t[k + 1] if k + 1 < n else math.inf
            if t_next > t:
                return
            p = self._pose_estimate(k)
            dist_next = self._kf_dist[k + 1] if k + 1 < n else self._distance
            frame = Keyframe(
                k,
                X(k),
                self._kf_t[k],
                t_next,
                dist_next - self._kf_dist[k],
                self._kf_dist[k],
                np.array([p.x(), p.y(), p.theta()]),
            )
            for name, src in self.sources.items():
                before = self._graph.size()
                src.close(frame, self, self._graph, self._values)
                self.stats.factors[name] += self._graph.size() - before
            self._closed += 1

    def _new_isam(self) -> gtsam.ISAM2:
        isam = gtsam.ISAM2Params()
        isam.setRelinearizeThreshold(self.params.relinearize_threshold)
        isam.relinearizeSkip = self.params.relinearize_skip
        isam.setFactorization(self.stats.factorization)
        return gtsam.ISAM2(isam)

    def _update(self) -> None:
        if self._graph.size() == 0 and self._values.size() == 0:
            return
        try:
            self.isam.update(self._graph, self._values)
            if self._loop_closed:
                for _ in range(LOOP_EXTRA_UPDATES):
                    self.isam.update()
            self._committed += self._graph.size()
        except RuntimeError as exc:  # gtsam's IndeterminantLinearSystemException and kin
            self._recover(exc)
        self._loop_closed = False
        self.stats.updates += 1
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._own = 0
        self._estimate_dirty = True

    def _solve_batch(self) -> None:
        """Levenberg-Marquardt over every factor iSAM2 holds, from its estimate (module
        docstring); iSAM2 is rebuilt at the optimum. Kept only if it lowers the graph's
        error; a solve gtsam refuses leaves iSAM2 as it was."""
        self._batch_distance = self._distance
        if self._committed == 0:
            return
        factors = self.isam.getFactorsUnsafe()
        graph = gtsam.NonlinearFactorGraph()
        for i in range(factors.size()):
            if factors.exists(i):
                graph.push_back(factors.at(i))
        start = self.isam.calculateEstimate()
        try:
            optimum = gtsam.LevenbergMarquardtOptimizer(graph, start).optimize()
            if graph.error(optimum) >= graph.error(start):
                return
            isam = self._new_isam()
            isam.update(graph, optimum)
        except RuntimeError as exc:  # as in _update
            self.stats.last_failure = " ".join(str(exc).split())[:200]
            return
        self.isam = isam
        self._committed = graph.size()
        self.stats.batch_solves += 1
        self._estimate_dirty = True

    def _recover(self, exc: RuntimeError) -> None:
        """gtsam refused the pending update (module docstring): rebuild iSAM2 from the
        factors that stood before it plus the update's own (priors, odometry), with every
        variable at its last linearization point and the new ones at their initial values;
        the update's source factors are dropped."""
        failed = self.isam.getFactorsUnsafe()
        kept = gtsam.NonlinearFactorGraph()
        for i in range(self._committed):
            kept.push_back(failed.at(i))
        for i in range(self._own):
            kept.push_back(self._graph.at(i))
        values = gtsam.Values(self.isam.getLinearizationPoint())
        for key in self._values.keys():  # noqa: SIM118 (gtsam.Values is no dict)
            if values.exists(key):
                values.erase(key)
        values.insert(self._values)
        self.stats.failed_updates += 1
        self.stats.dropped_factors += self._graph.size() - self._own
        self.stats.last_failure = " ".join(str(exc).split())[:200]
        self.isam = self._new_isam()
        try:
            self.isam.update(kept, values)
        except RuntimeError:
            if self.stats.factorization == "QR":
                raise
            self.stats.factorization = "QR"  # Cholesky refused what stood (module docstring)
            self.isam = self._new_isam()
            self.isam.update(kept, values)
        self._committed = kept.size()
