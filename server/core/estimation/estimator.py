"""The pose estimator behind the pipeline: one interface, one implementation per EKF mode.

The pipeline hands every estimator the same inputs and never asks which mode it runs:

- :meth:`PoseEstimator.on_odometry` with two successive odometry poses ``prev``, ``cur``
  (x, y, phi) [m, m, rad] in the start frame, ``dt`` [s] between them, the last
  :class:`~server.core.events.DriveCommand` and the reading's time ``t`` [s];
- :meth:`PoseEstimator.on_heading` with an aligned NorthStar heading ``theta`` [rad]
  (world frame), its time ``t`` [s] and the distance driven so far [m];
- :meth:`PoseEstimator.on_northstar_position` with every NorthStar reading's x/y [m] in its
  room frame (None without a fix) and the distance driven so far [m];
- :meth:`PoseEstimator.observe_wall_base` with one scan's wall-base points.

What each mode does with them (:data:`ESTIMATORS`, built by :func:`make_estimator`):

``odometry`` — the pose is the odometry pose ``cur``; headings and walls are ignored.

``thesis`` — the original system, on :class:`~server.core.estimation.ekf.PoseEKF`: each
odometry step predicts from the *commanded* motion (the command's body velocity turned into
wheel speeds) and corrects with ``z = (x_odo, y_odo[, theta_ns])``; a NorthStar heading is
kept and used by the next odometry step if it is at most ``HEADING_FRESH_S`` old.

``increment`` — on :class:`~server.core.estimation.ekf.PoseEKF`: the odometry increment in
the robot frame (:func:`server.core.kinematics.body_increment`) divided by ``dt`` gives the
wheel speeds that predict; the headings, averaged over each ``heading_window_m`` of travel
(:class:`~server.core.estimation.heading.HeadingWindow`), correct.

``slam`` — ``increment`` on :class:`~server.core.estimation.slam.WallSlamEKF`, plus the
wall-base points as point-to-line observations of the walls in the state, and each room
visit's NorthStar x/y as a measurement of the forward scale
(:class:`~server.core.estimation.distance_scale.DistanceScaleWindow`); the other modes
ignore the NorthStar's x/y.

A mode switch (:func:`make_estimator` with the previous estimator) starts the new mode at
the previous pose; ``thesis`` and ``increment`` share the filter type, so between them the
same PoseEKF (state, covariance, gate counts) carries on, and the heading window carries
over in every switch.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar

import numpy as np

from drivers.omnidrive import DriveLayout
from server.core.estimation.distance_scale import DistanceScaleWindow
from server.core.estimation.ekf import PoseEKF
from server.core.estimation.heading import HeadingWindow
from server.core.estimation.pose_filter import HeadingStats, PoseFilter
from server.core.estimation.slam import WallSlamEKF
from server.core.events import DriveCommand
from server.core.kinematics import body_increment
from server.core.params import Params

#: A NorthStar heading is fresh enough for the ``thesis`` correction for this long [s].
HEADING_FRESH_S = 0.25

Pose = tuple[float, float, float]


class PoseEstimator(ABC):
    """One EKF mode: what it makes of odometry, headings and walls (module docstring)."""

    #: The ``FilterParams.mode`` this estimator implements.
    mode: ClassVar[str]

    def __init__(
        self,
        params: Params,
        drive: DriveLayout,
        window: HeadingWindow,
        pose: Pose,
        odometry_pose: Pose,
        previous: PoseFilter | None,
    ) -> None:
        """Start at ``pose`` (``odometry_pose`` for the ``odometry`` mode) with the shared
        heading ``window``; ``previous`` is the previous mode's filter, if any."""
        self.params = params
        self.drive = drive
        self.window = window
        self._start(pose, odometry_pose, previous)

    @abstractmethod
    def _start(self, pose: Pose, odometry_pose: Pose, previous: PoseFilter | None) -> None:
        """Set up the mode's own state (see :meth:`__init__`)."""

    @property
    @abstractmethod
    def pose(self) -> np.ndarray:
        """The current estimate (x, y, theta) [m, m, rad] in the world (start) frame."""

    @property
    @abstractmethod
    def covariance(self) -> np.ndarray | None:
        """The pose covariance (3x3) [m^2, rad^2], or None for a mode without one."""

    @property
    @abstractmethod
    def heading_stats(self) -> HeadingStats:
        """How many headings this mode's gate accepted and rejected."""

    @abstractmethod
    def on_odometry(
        self, t: float, prev: Pose | None, cur: Pose, dt: float, command: DriveCommand | None
    ) -> None:
        """One odometry reading: ``cur`` after ``prev`` (None for the first), ``dt`` [s]."""

    @abstractmethod
    def on_heading(self, t: float, theta: float, distance_m: float) -> None:
        """An aligned NorthStar heading ``theta`` [rad] at time ``t`` [s], after
        ``distance_m`` [m] driven."""

    def on_northstar_position(
        self, t: float, xy: tuple[float, float] | None, distance_m: float
    ) -> None:
        """A NorthStar reading's x/y [m] in its room's frame (None without a fix) at time
        ``t`` [s], after ``distance_m`` [m] driven (used by ``slam`` only)."""
        return None

    def observe_wall_base(
        self, points_robot: np.ndarray, sides: np.ndarray, poses: np.ndarray
    ) -> int:
        """One scan's wall-base points (k x 2, robot frame [m]), sides (k,) and the poses
        (k x 3) at their times; returns how many corrected the pose (0 unless ``slam``)."""
        return 0

    def set_params(self, params: Params) -> None:
        """Apply new parameters from the next step on (the mode stays this one's)."""
        self.params = params
        self.window.window_m = params.ekf.heading_window_m


class OdometryEstimator(PoseEstimator):
    """Mode ``odometry``: the pose is the odometry's."""

    mode = "odometry"

    def _start(self, pose: Pose, odometry_pose: Pose, previous: PoseFilter | None) -> None:
        self._pose = odometry_pose
        self._stats = HeadingStats()

    @property
    def pose(self) -> np.ndarray:
        return np.array(self._pose)

    @property
    def covariance(self) -> None:
        return None

    @property
    def heading_stats(self) -> HeadingStats:
        return self._stats

    def on_odometry(
        self, t: float, prev: Pose | None, cur: Pose, dt: float, command: DriveCommand | None
    ) -> None:
        self._pose = cur

    def on_heading(self, t: float, theta: float, distance_m: float) -> None:
        """Headings are not used."""


class FilterEstimator(PoseEstimator):
    """A mode on a Kalman filter of type :attr:`filter_type`, started at ``pose`` unless the
    previous mode's filter is of the same type (then that one carries on)."""

    filter_type: ClassVar[type[PoseFilter]]

    def _start(self, pose: Pose, odometry_pose: Pose, previous: PoseFilter | None) -> None:
        if type(previous) is self.filter_type:
            self.filter = previous
        else:
            self.filter = self._new_filter(pose)

    def _new_filter(self, pose: Pose) -> PoseFilter:
        return self.filter_type(self.params.ekf, self.drive, initial=pose)

    @property
    def pose(self) -> np.ndarray:
        return self.filter.state

    @property
    def covariance(self) -> np.ndarray:
        return self.filter.covariance

    @property
    def heading_stats(self) -> HeadingStats:
        return self.filter.heading_stats

    def on_odometry(
        self, t: float, prev: Pose | None, cur: Pose, dt: float, command: DriveCommand | None
    ) -> None:
        if prev is not None and dt > 0.0:
            self._step(t, prev, cur, dt, command)

    @abstractmethod
    def _step(
        self, t: float, prev: Pose, cur: Pose, dt: float, command: DriveCommand | None
    ) -> None:
        """One odometry step with ``dt`` > 0."""

    def set_params(self, params: Params) -> None:
        super().set_params(params)
        self.filter.set_params(params.ekf)


class ThesisEstimator(FilterEstimator):
    """Mode ``thesis``: predict from the command, correct with odometry x, y and the
    fresh NorthStar heading."""

    mode = "thesis"
    filter_type = PoseEKF

    def _start(self, pose: Pose, odometry_pose: Pose, previous: PoseFilter | None) -> None:
        super()._start(pose, odometry_pose, previous)
        self._heading: tuple[float, float] | None = None  # (t, world theta)

    def _step(
        self, t: float, prev: Pose, cur: Pose, dt: float, command: DriveCommand | None
    ) -> None:
        v = np.array([command.vx, command.vy, command.omega]) if command else np.zeros(3)
        self.filter.predict(self.drive.body_to_wheels(v), dt)
        h, self._heading = self._heading, None
        fresh = h[1] if h is not None and t - h[0] <= HEADING_FRESH_S else None
        self.filter.correct_pose(cur[0], cur[1], fresh)

    def on_heading(self, t: float, theta: float, distance_m: float) -> None:
        self._heading = (t, theta)


class IncrementEstimator(FilterEstimator):
    """Mode ``increment``: odometry increments predict, windowed headings correct."""

    mode = "increment"
    filter_type = PoseEKF

    def _step(
        self, t: float, prev: Pose, cur: Pose, dt: float, command: DriveCommand | None
    ) -> None:
        dx, dy, dphi = body_increment(prev, cur)
        self.filter.predict(self.drive.body_to_wheels(np.array([dx, dy, dphi]) / dt), dt)

    def on_heading(self, t: float, theta: float, distance_m: float) -> None:
        window = self.window.add(theta, self.pose[2], distance_m)
        if window is not None:
            self.filter.correct_heading(window)


class SlamEstimator(IncrementEstimator):
    """Mode ``slam``: ``increment`` on the wall-SLAM filter, the walls correcting too."""

    mode = "slam"
    filter_type = WallSlamEKF
    filter: WallSlamEKF

    def _start(self, pose: Pose, odometry_pose: Pose, previous: PoseFilter | None) -> None:
        super()._start(pose, odometry_pose, previous)
        self.scale_window = DistanceScaleWindow.from_params(self.params.slam)

    def _new_filter(self, pose: Pose) -> WallSlamEKF:
        return WallSlamEKF(self.params.ekf, self.drive, initial=pose, slam=self.params.slam)

    def on_northstar_position(
        self, t: float, xy: tuple[float, float] | None, distance_m: float
    ) -> None:
        pose = self.pose
        done = self.scale_window.add(xy, (float(pose[0]), float(pose[1])), distance_m)
        if done is not None:
            self.filter.correct_distance_scale(done.ratio, done.variance)

    def observe_wall_base(
        self, points_robot: np.ndarray, sides: np.ndarray, poses: np.ndarray
    ) -> int:
        if len(points_robot) == 0:
            return 0
        return self.filter.observe_wall_base(points_robot, sides, poses)

    def set_params(self, params: Params) -> None:
        old = self.params.slam
        super().set_params(params)
        self.filter.set_params(params.ekf, params.slam)
        if params.slam != old:
            self.scale_window = DistanceScaleWindow.from_params(params.slam)


#: The estimator of each ``FilterParams.mode``.
ESTIMATORS: dict[str, type[PoseEstimator]] = {
    cls.mode: cls for cls in (ThesisEstimator, IncrementEstimator, OdometryEstimator, SlamEstimator)
}


def make_estimator(
    params: Params,
    drive: DriveLayout,
    previous: PoseEstimator | None = None,
    odometry_pose: Pose | None = None,
) -> PoseEstimator:
    """The estimator of ``params.ekf.mode``: a fresh one at the origin, or one taking over
    from ``previous`` (its pose, its heading window and, for the same filter type, its
    filter). ``odometry_pose`` is the latest odometry pose in the start frame (the
    ``odometry`` mode's estimate; the origin before the first reading)."""
    origin = (0.0, 0.0, 0.0)
    if previous is None:
        window = HeadingWindow(params.ekf.heading_window_m)
        pose: Pose = origin
    else:
        window = previous.window
        pose = tuple(previous.pose)
    estimator = ESTIMATORS[params.ekf.mode](
        params,
        drive,
        window,
        pose=pose,
        odometry_pose=odometry_pose or origin,
        previous=getattr(previous, "filter", None),
    )
    estimator.set_params(params)
    return estimator
