"""The deterministic pipeline: events in, pose, map and drive commands out.

``Pipeline.step(event)`` reads like the system's block diagram::

    OdometryReading -> the estimator's odometry step (with the last command)
    HeadingReading  -> align the NorthStar frame, then the estimator's heading step
    DriveCommand    -> remember the commanded motion
    LaserScan       -> wait until the pose covers the scan; take its wall-base points
                       (the estimator may correct the pose with them); keep its ranges
                       in the map with the best poses at its first and last beam
                       (unless the robot stands still and the scan repeats the last
                       mapped one) and the wall-base points in the landmark input
    IrReading / BumperReading -> the navigator (which also takes the pose after each
                       odometry reading and each scan's wall-base points)
    ParamChange     -> apply the new parameters

and returns the navigator's :class:`DriveCommand` after odometry, IR and bumper events.

The *best trajectory* (:meth:`Pipeline.best_trajectory`) is the smoother's when it runs, the
EKF's otherwise. The map keeps every scan as measured with the poses it was projected with
(:mod:`server.core.mapping.mapstore`); after a smoother update, at most every
``smoother.reproject_interval_s`` of event time, the chunks the smoother moved by more than
``smoother.reproject_m`` are re-projected (only the chunks whose bound on that move,
:mod:`server.core.mapping.follow_bounds`, reaches it are compared: the same chunks move),
and at the end of the stream every chunk that moved at all (:meth:`Pipeline.flush`). A
re-tune's re-run defers all of that to its end (:meth:`Pipeline.catch_up`). The EKF never
revises a past pose, so without the smoother nothing is re-projected.
What each EKF mode does with odometry, headings and wall-base points is the estimator's
(:mod:`server.core.estimation.estimator`): the pipeline calls it the same way in every mode.
It reads no clock and does no I/O: the same events give bit-identical trajectories and
maps.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from drivers.angles import wrap_angle
from server.core.estimation.estimator import PoseEstimator, make_estimator
from server.core.estimation.heading import NorthStarAlignment
from server.core.estimation.smoother import Smoother
from server.core.estimation.smoother_sources import make_smoother
from server.core.events import (
    EVENT_TYPES,
    BumperReading,
    DriveCommand,
    Event,
    HeadingReading,
    IrReading,
    LaserScan,
    OdometryReading,
    ParamChange,
)
from server.core.kinematics import OdometryCorrection, odometry_to_start_frame
from server.core.landmarks.detection import Landmarks, detect
from server.core.landmarks.wall_base import WallBaseSequences, scan_wall_base
from server.core.mapping.follow_bounds import FollowBounds
from server.core.mapping.mapstore import MapStore
from server.core.mapping.projection import (
    BeamGeometry,
    RobotFrameScan,
    robot_to_world,
    scan_in_robot_frame,
)
from server.core.mapping.trajectory import PoseStdLog, TrajectoryLog
from server.core.navigation import Navigator
from server.core.params import LandmarkParams, Params

#: A scan waits at most this long [s] of event time for odometry to cover its last beam.
SCAN_WAIT_S = 0.5
#: Landmarks are detected again once this many wall-base points arrived since the last run.
REDETECT_POINTS = 50


class LandmarkKey(NamedTuple):
    """What a landmark detection was made on: the number of wall-base points, the poses
    that placed them (:meth:`Pipeline._landmark_poses`) and the landmark parameters."""

    points: int
    poses: int
    params: LandmarkParams


@dataclass
class Counts:
    """What the pipeline has consumed so far."""

    events: int = 0
    scans: int = 0
    odometry: int = 0
    headings: int = 0
    headings_no_fix: int = 0
    scans_dropped: int = 0
    scans_static: int = 0  # scans that added no map points (``laser.skip_static_scans``)


class Pipeline:
    """One mapping run: pose estimator, map, navigator; fed one event at a time."""

    def __init__(self, params: Params | None = None, chunk_size: int = 50_000) -> None:
        self.params = params or Params()
        self.drive = self.params.robot.layout()
        self._mount = self.params.laser.mount.matrix()
        self.estimator: PoseEstimator = make_estimator(self.params, self.drive)
        self.navigator = Navigator(self.params.navigation)
        #: the back end (``params.smoother.enabled``): every past pose re-estimated
        self.smoother: Smoother | None = (
            make_smoother(self.params.smoother, self.params.ekf, self.drive, self.params.slam)
            if self.params.smoother.enabled
            else None
        )
        ekf = self.params.ekf
        self.alignment = NorthStarAlignment(
            ekf.heading_align_readings, ekf.heading_align_distance_m
        )
        self.odometry_distance_m = 0.0
        self.map = MapStore(chunk_size)
        self.wall_base = WallBaseSequences()
        self._landmarks: tuple[LandmarkKey, Landmarks] | None = None
        self.trajectory = TrajectoryLog()
        #: the estimate's s.d. along and across the travel, at each EKF pose
        self.pose_std = PoseStdLog()
        self.odometry_trajectory = TrajectoryLog()
        self.northstar_trajectory = TrajectoryLog()
        self.counts = Counts()
        self.now = -np.inf
        self.last_ir: IrReading | None = None
        self.last_bumper: BumperReading | None = None
        self._origin: tuple[float, float, float] | None = None
        self._odometry_correction = OdometryCorrection()  # calibrated scale factors
        self._odo_pose: tuple[float, float, float] | None = None
        self._odo_t = 0.0
        self._command: DriveCommand | None = None
        self._pending: deque[LaserScan] = deque()
        self._beams: BeamGeometry | None = None
        #: (angles, mount) the cached geometry was last found to fit (:meth:`_geometry`)
        self._beams_checked: tuple[np.ndarray, np.ndarray] | None = None
        #: (pose, ranges, in-window mask) of the last scan that added map points
        self._last_mapped: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        #: (smoother updates, event time) of the last comparison of map and smoother
        self._followed: tuple[int, float] = (0, -np.inf)
        #: which chunks that comparison must look at (:mod:`server.core.mapping.follow_bounds`)
        self._bounds = FollowBounds()
        #: the comparisons that re-projected chunks (:meth:`_landmark_poses`)
        self._reprojections = 0
        #: re-running a history nobody watches (:meth:`catch_up`)
        self._catching_up = False

    # -- the block diagram ---------------------------------------------------------------
    def step(self, event: Event) -> DriveCommand | None:
        """Consume one event; return the command to send, if this event produces one."""
        if not isinstance(event, EVENT_TYPES):
            raise TypeError(f"not a pipeline event: {type(event).__name__}")
        self.counts.events += 1
        self.now = max(self.now, event.t)
        command = None
        match event:
            case OdometryReading():
                self._on_odometry(event)
                command = self._navigate(event.t)
            case LaserScan():
                self._pending.append(event)
            case HeadingReading():
                self._on_heading(event)
            case DriveCommand():
                self._command = event
            case IrReading():
                self.last_ir = event
                self.navigator.on_ir(event.t, event.distances_m)
                command = self._navigate(event.t)
            case BumperReading():
                self.last_bumper = event
                self.navigator.on_bumper(event.pressed)
                command = self._navigate(event.t)
            case ParamChange():
                self.apply_params(self.params.updated(event.changes))
        if self._pending:
            self._project_pending()
        if self.smoother is not None and not self._catching_up:
            self._follow_smoother(force=False)
        return command

    def flush(self) -> None:
        """End of the stream: project the scans still waiting, with the last pose held;
        with the smoother, solve it and project every chunk with its final poses exactly
        (a re-projection threshold of 0: the map is then the same whatever the path to
        it, e.g. a re-tune that caught up, :meth:`catch_up`, which it ends)."""
        self.now = np.inf
        self._catching_up = False
        self._project_pending()
        if self.smoother is not None:
            self.smoother.flush()
            self._follow_smoother(force=True, threshold_m=0.0)

    def catch_up(self, on: bool) -> None:
        """Re-running a history nobody watches (a re-tune, :mod:`server.app.retune`): while
        on, scans are kept with the EKF's poses and the map does not follow the smoother,
        which saves a smoothed pose per scan and a comparison of the whole map per smoother
        update; turned off, the whole map is brought to the smoother's poses at once (a
        forced :meth:`_follow_smoother`). Trajectories, smoother and landmark input are the
        same either way, and so is the map after :meth:`flush`. Without the smoother it
        changes nothing."""
        was, self._catching_up = self._catching_up, on
        if was and not on and self.smoother is not None:
            self._follow_smoother(force=True)

    @property
    def pose(self) -> np.ndarray:
        """The current pose estimate (x, y, theta) in the world frame."""
        return self.estimator.pose

    def best_trajectory(self) -> TrajectoryLog:
        """The best trajectory at every odometry reading (a copy): the smoother's when it
        runs and has a keyframe, the EKF's otherwise (both in the world = start frame)."""
        sm = self._smoothing()
        return TrajectoryLog.of(sm.trajectory()) if sm is not None else self.trajectory.copy()

    def _smoothing(self) -> Smoother | None:
        """The smoother when the best trajectory is its own (it runs and has a keyframe)."""
        sm = self.smoother
        return sm if sm is not None and sm.n_keyframes else None

    def reproject_lever_m(self) -> float:
        """How far from the robot a map point can be horizontally [m]: the range window's
        end plus the mount's offset (the lever of a heading change, mapstore.pose_change)."""
        lp = self.params.laser
        return lp.max_range_m + math.hypot(lp.mount.x, lp.mount.y)

    def apply_params(self, params: Params) -> None:
        """Switch to new parameters; the pose carries over when the mode changes."""
        if params.ekf.mode != self.params.ekf.mode:
            self.estimator = make_estimator(params, self.drive, self.estimator, self._odo_pose)
        else:
            self.estimator.set_params(params)
        self.params = params
        self._mount = params.laser.mount.matrix()
        self.navigator.set_params(params.navigation)
        if self.smoother is not None:
            self.smoother.set_params(params.smoother, params.ekf)

    def landmarks(self) -> Landmarks:
        """Walls, corners and the ceiling detected over every wall-base point so far, each
        placed with the best trajectory (in ``slam`` mode the EKF placed them with its
        corrected poses; with the smoother they are re-placed with its trajectory).
        Detection runs again when the landmark parameters change, the map re-projected
        chunks to follow the smoother (:meth:`_follow_smoother`: a smoother update that
        moved no chunk by ``reproject_m`` moves no landmark by much either, and a viewer's
        5 Hz status would otherwise detect anew after every update), or ``REDETECT_POINTS``
        new points came. A caller that must not hold the pipeline during detection uses
        the three steps :meth:`fresh_landmarks`, :meth:`landmark_input` and
        :meth:`keep_landmarks`."""
        found = self.fresh_landmarks()
        if found is None:
            key, sequences = self.landmark_input()
            found = detect(sequences, key.params)
            self.keep_landmarks(key, found)
        return found

    def fresh_landmarks(self) -> Landmarks | None:
        """The last detection if it is still current (see :meth:`landmarks`), else None."""
        if self._landmarks is not None:
            key, cached = self._landmarks
            if (
                key.params == self.params.landmarks
                and key.poses == self._landmark_poses()
                and len(self.wall_base) - key.points < REDETECT_POINTS
            ):
                return cached
        return None

    @property
    def last_landmarks(self) -> Landmarks | None:
        """The last detection, current or not (None before the first)."""
        return self._landmarks[1] if self._landmarks is not None else None

    def landmark_input(self) -> tuple[LandmarkKey, WallBaseSequences]:
        """What a detection needs: its key and a snapshot of the wall-base sequences, placed
        with the best trajectory, that later steps do not change."""
        key = LandmarkKey(len(self.wall_base), self._landmark_poses(), self.params.landmarks)
        sm = self._smoothing()
        if sm is None:
            return key, self.wall_base.snapshot()
        return key, self.wall_base.replaced(self.trajectory.interpolate, sm.poses_at)

    def keep_landmarks(self, key: LandmarkKey, found: Landmarks) -> None:
        """Keep a detection made on :meth:`landmark_input` (an older one than kept is not)."""
        old = self._landmarks[0] if self._landmarks is not None else None
        if old is None or key.params != old.params or key[:2] >= old[:2]:
            self._landmarks = (key, found)

    def _landmark_poses(self) -> int:
        """Which poses place the landmark input: 0 the EKF's, 1 + the number of
        re-projections of the map the smoother's (:meth:`landmarks`)."""
        return 1 + self._reprojections if self._smoothing() is not None else 0

    def command_at(self, t: float) -> DriveCommand:
        """The navigator's command at time ``t`` (for a session tick with no event)."""
        return self._navigate(t)

    # -- steps ---------------------------------------------------------------------------
    def _on_odometry(self, ev: OdometryReading) -> None:
        self.counts.odometry += 1
        self.navigator.on_odometry(ev.t)
        scale = self.params.robot.odometry_scale
        raw = self._odometry_correction.correct(
            (ev.x, ev.y, ev.phi), (scale.forward, scale.lateral, scale.rotation)
        )
        if self._origin is None:
            self._origin = raw
        cur = odometry_to_start_frame(self._origin, raw)
        prev, prev_t = self._odo_pose, self._odo_t
        self._odo_pose, self._odo_t = cur, ev.t
        self.odometry_trajectory.append(ev.t, *cur)
        if prev is not None:
            self.odometry_distance_m += math.hypot(cur[0] - prev[0], cur[1] - prev[1])
        self.estimator.on_odometry(ev.t, prev, cur, ev.t - prev_t, self._command)
        pose = self.pose
        self.trajectory.append(ev.t, *pose)
        covariance = self.estimator.covariance
        if covariance is not None:
            self.pose_std.append(ev.t, float(pose[2]), covariance)
        if self.smoother is not None:
            self.smoother.add_odometry(ev.t, cur)
        self.navigator.on_pose(ev.t, *cur, estimate=(float(pose[0]), float(pose[1])))

    def _on_heading(self, ev: HeadingReading) -> None:
        self.counts.headings += 1
        xy = (ev.x, ev.y) if ev.ok else None
        self.estimator.on_northstar_position(ev.t, xy, self.odometry_distance_m)
        if self.smoother is not None and self._odo_pose is not None:
            odo = (self._odo_pose[0], self._odo_pose[1])
            self.smoother.observe("northstar_xy", ev.t, (xy, odo, self.odometry_distance_m))
        if not ev.ok:
            self.counts.headings_no_fix += 1
            return
        if not self.alignment.ready:
            pose = tuple(self.pose)
            self.alignment.observe((ev.x, ev.y, ev.theta), pose, self.odometry_distance_m)
            return
        self.northstar_trajectory.append(ev.t, *self.alignment.pose(ev.x, ev.y, ev.theta))
        theta = self.alignment.heading(ev.theta)
        self.estimator.on_heading(ev.t, theta, self.odometry_distance_m)
        if self.smoother is not None:
            self.smoother.observe("heading", ev.t, theta)

    def _project_pending(self) -> None:
        lp = self.params.laser
        while self._pending:
            scan = self._pending[0]
            t_end = scan.t + (scan.angles.size - 1) * scan.time_increment
            covered = self.trajectory.last_t >= t_end
            if not covered and self.now - t_end < SCAN_WAIT_S:
                return
            self._pending.popleft()
            if len(self.trajectory) == 0:
                self.counts.scans_dropped += 1
                continue
            geometry = self._geometry(scan)
            rf = scan_in_robot_frame(scan, geometry, lp.min_range_m, lp.max_range_m)
            self._wall_base(scan.t, rf)
            mid = 0.5 * (scan.t + t_end)
            ts = (scan.t, t_end) if lp.deskew else (mid, mid)
            ekf = self.trajectory.interpolate(np.array([*ts, mid]))  # at ts and mid at once
            if self._static(scan, ekf[2], rf.beams):
                self.counts.scans_static += 1
            else:
                sm = self._smoothing()
                smoothed = sm is not None and not self._catching_up
                if smoothed:
                    self._bound_estimate(sm)
                open_chunk = self.map.open_index
                self.map.append(
                    self.counts.scans,
                    scan.t,
                    scan.time_increment,
                    geometry,
                    rf.beams,
                    rf.ranges_m,
                    ts,
                    # the best poses at ts (while catching up, the EKF's)
                    sm.poses_at(np.array(ts)) if smoothed else ekf[:2],
                )
                if self.smoother is not None and not (smoothed and sm.odometry.last_t >= ts[1]):
                    # the EKF's poses, or the odometry held past its last reading (which
                    # later readings move): poses the bounds do not follow
                    self._bounds.unknown(self.map, open_chunk)
            self.counts.scans += 1

    def _follow_smoother(self, force: bool, threshold_m: float | None = None) -> None:
        """Re-project the map chunks the smoother moved by more than ``threshold_m`` [m]
        (default ``smoother.reproject_m``; module docstring): after a smoother update, at
        most every ``reproject_interval_s``, or now if ``force``."""
        sm, sp = self.smoother, self.params.smoother
        updates, t_last = self._followed
        if sm is None or not sm.n_keyframes:
            return
        if not force and (
            sm.stats.updates == updates or self.now - t_last < sp.reproject_interval_s
        ):
            return
        self._followed = (sm.stats.updates, self.now)
        threshold = sp.reproject_m if threshold_m is None else threshold_m
        self._bound_estimate(sm)
        indices = None if force else self._bounds.candidates(self.map, threshold)
        if indices is not None and not len(indices):
            return
        done = self.map.reproject(sm.poses_at, threshold, self.reproject_lever_m(), indices)
        self._bounds.compared(self.map, done.compared, done.moved_m, done.changed)
        if done.changed:
            self._reprojections += 1

    def _bound_estimate(self, sm: Smoother) -> None:
        """Bring the chunks' bounds to the smoother's current estimate."""
        self._bounds.estimate(self.map, sm.corrections(), sm.odometry, self.reproject_lever_m())

    def _static(self, scan: LaserScan, pose: np.ndarray, beams: np.ndarray) -> bool:
        """Whether ``scan``, taken at the EKF ``pose`` (x, y, theta) of its middle beam,
        repeats the last mapped scan from the same pose (the rule of
        :class:`server.core.params.LaserParams` ``skip_static_scans``); if not, it becomes
        the new reference. ``beams``: its beams in the range window
        (:func:`server.core.mapping.projection.valid_beams`)."""
        lp = self.params.laser
        if not lp.skip_static_scans:
            self._last_mapped = None
            return False
        ranges = scan.ranges_m
        valid = np.zeros(ranges.shape, dtype=bool)
        valid[beams] = True
        last = self._last_mapped
        if last is not None and last[1].shape == ranges.shape:
            pose0, ranges0, valid0 = last
            moved = math.hypot(pose[0] - pose0[0], pose[1] - pose0[1])
            turned = abs(wrap_angle(pose[2] - pose0[2]))
            if moved < lp.static_motion_m and turned < lp.static_motion_m / lp.max_range_m:
                tol = lp.static_range_m
                changed = (valid != valid0) | (valid & valid0 & (np.abs(ranges - ranges0) > tol))
                if np.count_nonzero(changed) <= lp.static_changed_fraction * ranges.size:
                    return True
        self._last_mapped = (pose, ranges, valid)
        return False

    def _geometry(self, scan: LaserScan) -> BeamGeometry:
        """The beam geometry of ``scan``'s angles under the current mount (cached: a laser
        sends the same angles with every scan). The angle array and mount matrix last
        checked are remembered as objects, so a stream that shares one angle array between
        its scans (events are not modified once made) is not compared element by element
        at every scan."""
        seen = self._beams_checked
        if seen is None or seen[0] is not scan.angles or seen[1] is not self._mount:
            if self._beams is None or not self._beams.fits(scan.angles, self._mount):
                self._beams = BeamGeometry.of(scan.angles, self._mount)
            self._beams_checked = (scan.angles, self._mount)
        return self._beams

    def _wall_base(self, t: float, rf: RobotFrameScan) -> None:
        """The scan's wall-base points: observations for the estimator, then landmark input."""
        lm = self.params.landmarks
        sample = scan_wall_base(
            rf, lm.wall_band_deg, lm.ceiling_elevation_min_deg, lm.wall_floor_clearance_m
        )
        poses = self.trajectory.interpolate(sample.times)
        last_t = self.trajectory.last_t
        if self.estimator.observe_wall_base(sample.points[:, :2], sample.sides, poses):
            # the corrected pose, so that this scan is projected with it; the points' poses
            # change only if one is later than the pose before it (a scan that waited for
            # odometry): up to that pose, interpolation brackets with the same entries
            self.trajectory.append(last_t + 1e-6, *self.pose)
            if max(sample.times.tolist()) > last_t:
                poses = self.trajectory.interpolate(sample.times)
        self.wall_base.append_sample(t, sample, poses)
        if not len(sample.sides) or (self.smoother is None and not self.navigator.takes_walls):
            return
        odo = self.odometry_trajectory.interpolate(sample.times)  # the smooth odometry frame
        if self.smoother is not None:
            for p, code, ti, o in zip(
                sample.points, sample.sides.tolist(), sample.times.tolist(), odo, strict=True
            ):
                self.smoother.observe_all(ti, {"walls": (p[:2], code), "edges": (p[:2], code, o)})
        if self.navigator.takes_walls:
            self.navigator.on_walls(t, robot_to_world(sample.points, odo), sample.sides)

    def _navigate(self, t: float) -> DriveCommand:
        vx, vy, om = self.navigator.command(t)
        return DriveCommand(t, vx, vy, om)
