"""Calibration of the wheel odometry's scale factors and the laser mount's misalignment.

A push-broom laser scans the plane across the direction of travel, so driving forward
never shows in a range directly, and a map built with mis-scaled odometry is stretched
along the corridor without any range contradicting it. The routine below makes the laser
measure true displacements instead. It needs one flat wall within 4 m (any room or
corridor) and about 1.2 m of free floor around the robot (where the spin sees a cabinet, pillar,
door or glass within the stops' reach, it first drives up to SHIFT_MAX_M along the wall to a
plain stretch, or 3 m on to look again where none is in sight), and takes about 150 s
(about 210 s where it drives on).

Frames: robot x forward, y left, z up; the nominal push-broom mount (the parameter model's
:class:`server.core.params.LaserMount`) puts a laser beam at scan angle a in the robot's
y-z plane: y = r sin a, z = z_L + r cos a. ``L`` of a scan is the median of r sin a over
the beams within SIDE_HALF_WIDTH of a = +90 deg: the distance along the scan plane's
horizontal left direction u to whatever it meets. The odometry reports ``s`` times the
true motion per axis: s_x forward, s_y sideways, s_theta rotation (1 + k of
:mod:`drivers.sim.error_profile`); the mount's true rotation is R_delta R_nominal with
R_delta = Rz(psi) Ry(d_pitch) Rx(d_roll) about the robot's axes.

The routine (:class:`CalibrationRoutine`, driven on the odometry alone) and what each step
measures:

1. **Spin** on the spot 2.16 odometric turns at SPIN_RATE. The scans repeat when the robot
   has truly turned 2 pi, whatever the room; the odometric period P of the range vectors
   gives s_theta = P / (2 pi). The heading phi_w at which u is perpendicular to the nearest
   wall, and its distance d: L = d / cos(a - w) over the spin's scans within WALL_WINDOW
   of a local minimum of L, fitted linearly as 1 / L = (cos a cos w + sin a sin w) / d.
   Each local minimum (the smallest L within FACE_SEPARATION) is a flat face seen square
   on; a wall is one whose plane L cos(a - w) = d the spin sees over at least
   WALL_PLAIN_MIN of the scans within WALL_PLAIN of its normal (a cabinet's front or a
   pillar is nearer but ends within a few tens of degrees), and the nearest wall is used.
   Mount roll and pitch: a vertical wall seen at a heading Delta (true, from phi_w) appears
   in the nominal scan as a line y = c + b (z - z_L) with b = d_roll - d_pitch tan(Delta)
   (first order in the angles; the scan's own sweep while turning, kappa tan(Delta), taken
   out: kappa = true turn rate x time per step / angle per step), so a least-squares fit of
   b over the spin's scans near the
   two side walls (Delta within +-40 deg of phi_w and of phi_w + P/2; the floor's tilt,
   fixed in the world, turns with the robot and averages out over whole turns) gives both.
2. **Face** the wall: turn to phi_w (u perpendicular to it), and drive along it to a plain
   stretch if the spin saw something off the walls' planes (a cabinet, a pillar, a door,
   glass) where the stops' beams would meet them (:func:`_clear_shift`, up to SHIFT_MAX_M).
   Where no shift within SHIFT_MAX_M is clear, drive on MOVE_ON_M along the wall and do
   steps 1 and 2 again there, once (staying if no stretch is clear there either): on the
   development spots every one calibrated over 0.5 % off and 8 of the 9 refused had no
   clear shift (README, *Calibration*).
3. **Sideways** 0.3 m away from the wall and back: the robot moves along y, so
   L changes by -D_y cos(psi) (D_y the true sideways displacement): s_y = D_y,odo / D_y.
4. **Forward** 0.7 m parallel to the wall and back, then backward 0.7 m and back (a pair whose
   far end meets a door or recess, |dL| above PARALLEL_MAX_DL per metre, is left out): with
   theta the heading's angle to the wall (towards it positive) and alpha = theta + psi the
   beam's angle to the wall normal,
   L = d / cos(alpha) changes by -D_x sin(theta) / cos(alpha), D_x the true forward
   displacement: theta_1 = -asin(dL / D_x) with D_x = D_x,odo / s_x. The turn of step 2
   ends within a few hundredths of a degree of phi_w: alpha_1 = (phi - phi_w) / s_theta,
   and the mount's yaw psi = alpha_1 - theta_1.
5. **Forward at an angle**: turn by Delta = +25 deg and then -25 deg (true, with s_theta)
   from phi_w so that the scan plane meets the wall obliquely; at each, drive 0.7 m forward
   and back, then backward and back (an angle whose first stop does not see the wall at
   d / cos, or whose forward and backward legs disagree by more than OBLIQUE_SYMMETRY per
   metre, a door or recess at a far end, is left out): L changes by
   -D_x sin(theta_1 + Delta) / cos(alpha_1 + Delta), which gives D_x and
   s_x = D_x,odo / D_x. (Stops turned back square to the wall, where a heading error
   hardly moves L, did worse on the development spots: the turns' drift, millimetres per
   turn that the turn back does not undo, put the forward scale a median 0.33 % off
   against 0.16 % on 163 of them.) Steps 4 and 5 depend on each other through s_x; five
   fixed-point rounds settle both. Its standard error (``Calibration.forward_scale_se``): with both
   angles, theta_1 is where their mean s_x agree, so an error e of either mean moves s_x
   by e / 2: se = sqrt(se_+^2 + se_-^2) / 2, se_c = std / sqrt(n) of the angle's legs' own
   s_x; with one angle, se^2 = se_c^2 + (s_x cot(Delta) se_theta)^2, se_theta = |a - b| / 2
   of the headings a and b the forward and the backward parallel pair measure (a
   there-and-back pair drives over the same stretch of wall twice: a cabinet's edge or a
   door frame at its far end moves both of its legs alike, so it is one sample; on
   development random:1113 a single plain pair put theta_1 2 degrees off, the forward
   scale 3.6 % off, with the legs' own scatter claiming 0.3 %). With one angle and one
   plain pair the routine refuses (ONE_STRETCH). A calibration whose se exceeds
   FORWARD_SE_MAX is refused, however many legs it kept.
   **In a corridor** (a plain wall parallel to the first across the robot, seen to the
   right at every stop as R, the same median at a = -90 deg) the heading is measured
   instead of assumed. The routine holds the odometric heading while it drives, and the
   odometry's own curvature (unequal wheel radii) and slip truly turn the robot by a few
   mrad a leg; at 25 deg to the wall a turn eps moves L by about L tan(alpha) eps, which
   scaled D_x by about (1 + kappa L) with one wall (kappa the curvature [rad/m]: 0.6 %
   low with the simulated robot's). With both walls, S = L + R = W / cos(alpha) and
   n = (L - R) cos(alpha) = (L - R) W / S is the laser's distance to the left wall less
   that to the right one, whatever the heading: a leg moves n by -2 D_x sin(theta), and
   theta over the leg is the mean of the beam's measured angles at its two stops
   (|alpha| = acos(W / S)) less psi. W = S cos(alpha_1) at the face stop (where W
   hardly depends on alpha_1), and alpha_1 itself = mean over the two oblique angles of
   alpha_c - Delta_c at their first stops (the face turn's own residual is only as good
   as the spin's wall heading). A stop with nothing to the right, an angle off the turned
   one by more than CORRIDOR_ANGLE_TOL or the two angles disagreeing on alpha_1 by more
   than CORRIDOR_PARALLEL leave the one-wall measure in force.

Each L above is the median over a settled stop (SETTLE_S at rest, the first 0.5 s left
out), corrected for the floor's tilt at that spot: rolled by rho (left side up), the laser
at height z_L moves by -z_L rho sideways, so L = d + z_L rho, while the floor appears in
the nominal scan as the line z = c + sigma y with sigma = -(rho + d_roll). Each stop's L
is therefore taken as L + z_L sigma (d_roll, the same at every stop, cancels in the
differences), sigma fitted to the floor points of all the stop's scans at once (beams
within FLOOR_BAND_M of the floor, less the foot of the wall or object that ends the floor
on each side). The beams reach the floor only beyond z_L tan(30 deg) = 0.69 m, so at a stop
nearer a wall than that the other side's floor alone gives sigma; a stop where it moves L
by more than FLOOR_SE_MAX_M (z_L times its standard error), or where no floor shows, is
refused. The laser's offsets (its position on the robot) are not estimated: a centimetre of
them moves the map by a centimetre, and the routine cannot tell them from the wall's
position.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from drivers.angles import wrap_angle
from server.core.events import DriveCommand, Event, LaserScan, OdometryReading
from server.core.params import LaserMount

SPIN_RATE = 0.4  # [rad/s]
SPIN_TURNS = 2.16  # odometric turns: at least 2 true turns for s_theta up to 1.08
PERIOD_SEARCH = (0.92, 1.08)  # s_theta search range
SIDEWAYS_M = 0.3
FORWARD_M = 0.7
OBLIQUE_RAD = math.radians(25.0)
SETTLE_S = 1.5
SETTLE_SKIP_S = 0.5
MOVE_SPEED = 0.2  # [m/s]
TURN_RATE = 0.4  # [rad/s]
SIDE_HALF_WIDTH = math.radians(6.0)
WALL_FIT_HALF_WIDTH = math.radians(35.0)
WALL_WINDOW = math.radians(40.0)
#: The spin's nearest faces: L smallest within this either side (odometric) [rad].
FACE_SEPARATION = math.radians(30.0)
#: How far either side of a face's normal (true) the spin looks for its plane [rad], and
#: the fraction of those scans that must see it for the face to count as a wall.
WALL_PLAIN = math.radians(55.0)
WALL_PLAIN_MIN = 0.5
#: Farthest drive along the wall to a stretch clear of obstacles [m]; a return this near
#: the robot's path (either side of it) blocks the drive [m]; no return where a wall would
#: be nearer than this is an obstacle (glass) [m].
SHIFT_MAX_M = 2.0
#: Where no shift within SHIFT_MAX_M clears the walls, the drive along the wall to a second
#: spot, where the routine spins and looks again (once) [m]: beyond the spin's view of the
#: wall (d tan(WALL_PLAIN), 1.5 m at 1 m) and within the laser's reach along the path.
MOVE_ON_M = 3.0
PATH_HALF_WIDTH_M = 0.35
WALL_EXPECT_M = 5.0
#: A spin scan whose L is off the fitted wall by more than this is not the wall [m].
WALL_FIT_OUTLIER_M = 0.03
MAX_WALL_M = 4.0
#: A turn or move that takes longer (the robot is blocked) ends the routine [s].
STEP_LIMIT_S = 30.0
FLOOR_BAND_M = 0.06
#: The points this near the outermost floor point of a side are the foot of a wall [m].
FLOOR_FOOT_M = 0.05
#: A stop whose floor tilt is this uncertain, in range (z_L times its standard error), is
#: refused [m].
FLOOR_SE_MAX_M = 0.001
#: The floor points must span this much across the scan plane [m] (the standard error
#: decides; this keeps the fit away from a few points at one spot).
FLOOR_SPAN_M = 0.15
#: Plausible |dL| per metre driven along the wall (the mount's yaw is within a few degrees).
PARALLEL_MAX_DL = 0.06
#: Largest difference of |dL| per metre between the oblique legs of one angle (noise and
#: the floor's tilt give a few millimetres per metre): more is a door or a recess.
OBLIQUE_SYMMETRY = 0.008
#: An oblique stop must see the wall within this of d / cos(alpha) [m].
OBLIQUE_SPOT_TOL_M = 0.02
#: Both walls of a corridor: the beam's angle measured at an oblique stop must be within
#: this of the turned one [rad] (more: a door or recess across), and the two oblique
#: angles must agree on alpha_1 within CORRIDOR_PARALLEL [rad] (more: walls not parallel).
#: Both angles are measured against the odometric turn between them, which the wheels'
#: slip puts a few tenths of a degree off (development random:1161's second spot: 0.55°,
#: where the one-wall measure then put the forward scale 2.4 % off).
CORRIDOR_ANGLE_TOL = math.radians(2.0)
CORRIDOR_PARALLEL = math.radians(1.0)
#: Largest standard error of the forward scale the routine accepts (a fraction).
FORWARD_SE_MAX = 0.008
NOT_PLAIN = (
    "the wall is not plain where the robot drove along it (a door, a recess?): "
    "start the routine beside a plain stretch of wall"
)

ONE_STRETCH = (
    "the robot's heading to the wall could be measured on one stretch of wall only (a door, "
    "a recess or a cabinet at the other), and the oblique legs saw the wall at one angle "
    "only: the forward scale cannot be checked; start the routine beside a plain stretch of "
    "wall"
)


class CalibrationError(ValueError):
    """The routine's data cannot give a calibration (no wall in reach, too few scans)."""


#: Prior s.d. of the odometry's turn scale error s_turn [-] (``slam.turn_scale_std``) once
#: the spin has measured s_theta: the routine's rotation scale is off by 0.02 % median,
#: 0.06 % worst on the development worlds (README), so 0.2 % covers it three times over.
#: With the uncalibrated prior (3 %) the filter re-learns the scale from the walls swept in
#: each turn and takes 0.5-1.6 % from them on a calibrated robot (random:1000, 1018 loop:
#: 0.7 deg of heading lost per 90 deg turn, every later wall placed with it).
CALIBRATED_TURN_SCALE_STD = 0.002
#: Prior s.d. of the smoother's distance scale error s_dist [-] (``smoother.distance_scale_std``)
#: once the oblique legs have measured the forward scale: the routine's forward scale is off
#: by 0.14 % median, 0.47 % worst on the development worlds (README). With the uncalibrated
#: prior (1 %) s_dist wanders where nothing along the track pins it (development random:1013
#: two-pass, no NorthStar: 1.24 % where the calibration left 0.12 %, the smoothed map 0.24 m
#: off against the filter's 0.12 m); at 0.2 % the development loops' smoothed position p90
#: went from 0.130 (worst 0.315) to 0.099 (0.220) m, the two-pass routes' from 0.071 (0.239)
#: to 0.062 (0.142) m.
CALIBRATED_DISTANCE_SCALE_STD = 0.002


@dataclass(frozen=True)
class Calibration:
    """The estimated scale factors (odometry / truth) and mount misalignment [rad]."""

    forward_scale: float
    lateral_scale: float
    rotation_scale: float
    mount_roll: float
    mount_pitch: float
    mount_yaw: float
    wall_distance_m: float
    #: standard error of forward_scale from the oblique legs' scatter (and, with one angle,
    #: the heading fit of the parallel legs); a heading error common to all legs is not in it
    forward_scale_se: float = math.nan
    #: whether both walls of a corridor measured the heading while driving (module
    #: docstring, 5.); with one wall the odometry's curvature kappa is not measured and
    #: reads as a forward scale 1 - kappa L (development spots: all 0.3-0.9 % low)
    both_walls: bool = False
    #: how far the routine drove along the wall to a second spot because no shift cleared
    #: the first (module docstring, 2.) [m]; 0 where it stayed
    moved_on_m: float = 0.0

    def mount(self, nominal: LaserMount) -> LaserMount:
        """The mount with the misalignment applied to the push-broom geometry the routine
        assumes: R = R_delta R_push-broom (``nominal`` gives the position x, y, z only, so a
        second calibration replaces the first instead of adding to it)."""
        nominal = LaserMount(x=nominal.x, y=nominal.y, z=nominal.z)
        r, p, y = self.mount_roll, self.mount_pitch, self.mount_yaw
        rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
        ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
        rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
        m = rz @ ry @ rx @ nominal.rotation()
        # R = Rz(yaw) Ry(pitch) Rx(roll): pitch = -asin(m20), roll = atan2(m21, m22),
        # yaw = atan2(m10, m00) (pitch stays off +-90 deg by the misalignment's size)
        pitch = -math.asin(max(-1.0, min(1.0, m[2, 0])))
        roll = math.atan2(m[2, 1], m[2, 2])
        yaw = math.atan2(m[1, 0], m[0, 0])
        return nominal.model_copy(update={"roll": roll, "pitch": pitch, "yaw": yaw})

    def params_update(self, nominal_mount: LaserMount) -> dict:
        """The partial parameter update (``Params.updated``) that applies this calibration:
        the scale factors, the mount, ``slam.turn_scale_std`` = CALIBRATED_TURN_SCALE_STD
        and ``smoother.distance_scale_std`` = CALIBRATED_DISTANCE_SCALE_STD (the rotation
        and forward scales are now known to that, not to the uncalibrated priors' percent)."""
        m = self.mount(nominal_mount)
        return {
            "slam": {"turn_scale_std": CALIBRATED_TURN_SCALE_STD},
            "smoother": {"distance_scale_std": CALIBRATED_DISTANCE_SCALE_STD},
            "robot": {
                "odometry_scale": {
                    "forward": self.forward_scale,
                    "lateral": self.lateral_scale,
                    "rotation": self.rotation_scale,
                }
            },
            "laser": {"mount": {"roll": m.roll, "pitch": m.pitch, "yaw": m.yaw}},
        }

    def describe(self) -> dict:
        """Readable figures: scale errors in percent, angles in degrees."""
        return {
            "forward_scale_pct": round(100 * (self.forward_scale - 1), 3),
            "forward_scale_se_pct": round(100 * self.forward_scale_se, 3),
            "lateral_scale_pct": round(100 * (self.lateral_scale - 1), 3),
            "rotation_scale_pct": round(100 * (self.rotation_scale - 1), 3),
            "mount_delta_rpy_deg": [
                round(math.degrees(a), 3)
                for a in (self.mount_roll, self.mount_pitch, self.mount_yaw)
            ],
            "wall_distance_m": round(self.wall_distance_m, 3),
            "heading_from_both_walls": self.both_walls,
            "moved_on_m": self.moved_on_m,
        }


class _Stop(NamedTuple):
    """A settled stop: L and R [m] (tilt-corrected medians; R NaN if too few returns) and
    the mean odometry pose (x, y, phi)."""

    left: float
    pose: np.ndarray
    right: float


@dataclass
class _Scan:
    phase: str
    t: float
    phi: float  # odometric heading (unwrapped) at the left beam's time [rad]
    ranges: np.ndarray
    left: float  # L [m]
    right: float  # R [m]: the same to the right (-u), NaN if nothing there
    tilt: float  # b = dy/dz of the left wall line (NaN if no line)
    skew: float  # odometric heading change per radian of scan angle while the scan ran


def _side_distance(angles: np.ndarray, ranges: np.ndarray, side: int) -> float:
    """L (``side`` +1) or R (-1): the median of ``side * r sin a`` over the beams within
    SIDE_HALF_WIDTH of ``a = side * 90 deg``, NaN with fewer than 5 returns."""
    sel = (np.abs(angles - side * math.pi / 2) <= SIDE_HALF_WIDTH) & np.isfinite(ranges)
    if sel.sum() < 5:
        return math.nan
    return float(np.median(side * ranges[sel] * np.sin(angles[sel])))


def _floor_slope(angles: np.ndarray, ranges: np.ndarray, height: float) -> tuple[float, float]:
    """(sigma, its standard error): the slope dz/dy of the floor line in the nominal scan,
    fitted to the beams of every row of ``ranges`` (K, N) at once (the scans of one stop,
    the robot at rest), NaN, NaN without enough floor.

    The floor points are those within FLOOR_BAND_M of z = 0, less the foot of whatever
    ends the floor on each side (a wall, a cabinet): the points within FLOOR_FOOT_M of the
    side's outermost |y|, which stand vertically on the floor. Left in, they tilted the
    first fit, and the trim to 1 cm then kept too few points wherever one side's floor is
    hidden (the beams reach the floor only beyond height * tan(30 deg) = 0.69 m at 0.4 m,
    so nearer a wall than that the scan sees that side's wall and no floor). The standard
    error is sqrt(s^2 / sum (y - mean y)^2), s^2 the residuals' variance."""
    ranges = np.atleast_2d(ranges)
    a = np.broadcast_to(angles, ranges.shape)
    ok = np.isfinite(ranges)
    y, z = ranges[ok] * np.sin(a[ok]), height + ranges[ok] * np.cos(a[ok])
    band = np.abs(z) < FLOOR_BAND_M
    for side in (y > 0, y < 0):
        if (band & side).any():
            band &= ~side | (np.abs(y) < np.abs(y[band & side]).max() - FLOOR_FOOT_M)
    floor = band
    slope = c = 0.0
    for _ in range(4):  # trimmed: what is left of an object on the floor is not floor
        if floor.sum() < 20 or np.ptp(y[floor]) < FLOOR_SPAN_M:
            return math.nan, math.nan
        slope, c = np.polyfit(y[floor], z[floor], 1)
        floor = band & (np.abs(z - (c + slope * y)) < 0.01)
    if floor.sum() < 20:
        return math.nan, math.nan
    slope, c = np.polyfit(y[floor], z[floor], 1)
    res = z[floor] - (c + slope * y[floor])
    spread = float(np.sum((y[floor] - y[floor].mean()) ** 2))
    return float(slope), math.sqrt(float(res @ res) / (floor.sum() - 2) / spread)


def _wall_tilt(angles: np.ndarray, ranges: np.ndarray, left: float) -> float:
    """Slope dy/dz of the wall line left of the robot (nominal frame), trimmed fit."""
    sel = (np.abs(angles - math.pi / 2) <= WALL_FIT_HALF_WIDTH) & np.isfinite(ranges)
    y, z = ranges[sel] * np.sin(angles[sel]), ranges[sel] * np.cos(angles[sel])
    keep = np.abs(y - left) < 0.3
    for _ in range(3):
        if keep.sum() < 20:
            return math.nan
        b, c = np.polyfit(z[keep], y[keep], 1)
        keep = np.abs(y - (c + b * z)) < 0.02
    return float(b)


@dataclass
class _Step:
    kind: str  # "spin", "settle", "turn", "move"
    label: str = ""
    amount: float = 0.0  # spin angle [rad] or settle time [s]
    target: Callable[[], tuple[float, float, float]] | None = None  # turn/move goal


@dataclass
class _Odo:
    t: list[float] = field(default_factory=list)
    x: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    phi: list[float] = field(default_factory=list)  # unwrapped


class CalibrationRoutine:
    """Drives the routine of the module docstring from odometry and estimates the result.

    Feed it every event (``step`` returns the drive command to send, or None); when
    ``done`` is true, :meth:`result` gives the :class:`Calibration`. ``error`` is set (and
    the robot stopped) when the data cannot give one. ``laser_height`` [m] is the nominal
    mount's height of the laser above the floor (``params.laser.mount.z``).
    """

    def __init__(self, laser_height: float) -> None:
        self.laser_height = laser_height
        self.odo = _Odo()
        self.scans: list[_Scan] = []
        self.done = False
        self.error: str | None = None
        self.phi_wall = math.nan
        self.period = math.nan
        self.wall_distance = math.nan
        self.shift = 0.0  # the drive along the wall before the stops [m]
        #: the drive along the wall to a second spot, where no shift cleared the first [m]
        self.moved_on = 0.0
        self._move_on = 0.0  # the drive the spin asks for (0: stay)
        self._spin = "spin"  # the label of the spin the stops use
        self.face_heading = math.nan
        self._phase = ""
        self._steps = self._plan()
        self._i = 0
        self._start: tuple[float, float, float, float] | None = None  # t, x, y, phi
        self._goal: tuple[float, float, float] | None = None
        self._result: Calibration | None = None
        self._command = (0.0, 0.0, 0.0)
        self._times: dict[str, tuple[float, float]] = {}
        self._angles = np.zeros(0)
        #: per stop, the standard error the floor's tilt fit puts on its L [m]
        self.floor_se: dict[str, float] = {}

    # -- plan ------------------------------------------------------------------------------
    def _plan(self) -> list[_Step]:
        def face() -> tuple[float, float, float]:
            self._analyse_spin()
            phi = self.odo.phi[-1]
            m = round((phi - self.phi_wall) / self.period)
            self.face_heading = self.phi_wall + m * self.period
            return (0.0, 0.0, self.face_heading)

        def oblique(sign: float) -> Callable[[], tuple[float, float, float]]:
            def goal() -> tuple[float, float, float]:
                turn = sign * OBLIQUE_RAD * self.period / (2 * math.pi)  # odometric
                return (0.0, 0.0, self.face_heading + turn)

            return goal

        def rel(dx: float, dy: float) -> Callable[[], tuple[float, float, float]]:
            return lambda: (dx, dy, self.odo.phi[-1])

        def shift() -> tuple[float, float, float]:
            if self._move_on:  # no plain stretch in sight: drive on and look again, once
                self.moved_on, self._move_on, self._spin = self._move_on, 0.0, "respin"
                self._steps[self._i + 1 : self._i + 1] = [
                    _Step("settle", "moved", 0.5),
                    _Step("spin", "respin", SPIN_TURNS * 2 * math.pi),
                    _Step("settle", "spun", 0.5),
                    _Step("turn", "face", target=face),
                    _Step("move", "shift", target=shift),
                ]
                return (self.moved_on, 0.0, self.odo.phi[-1])
            return (self.shift, 0.0, self.odo.phi[-1])

        steps = [
            _Step("settle", "start", 1.0),
            _Step("spin", "spin", SPIN_TURNS * 2 * math.pi),
            _Step("settle", "spun", 0.5),
            _Step("turn", "face", target=face),
            _Step("move", "shift", target=shift),
            _Step("settle", "p0", SETTLE_S),
            _Step("move", "side", target=rel(0.0, -SIDEWAYS_M)),
            _Step("settle", "p1", SETTLE_S),
            _Step("move", "side", target=rel(0.0, SIDEWAYS_M)),
            _Step("settle", "p2", SETTLE_S),
            _Step("move", "fwd", target=rel(FORWARD_M, 0.0)),
            _Step("settle", "p3", SETTLE_S),
            _Step("move", "fwd", target=rel(-FORWARD_M, 0.0)),
            _Step("settle", "p4", SETTLE_S),
            _Step("move", "back", target=rel(-FORWARD_M, 0.0)),
            _Step("settle", "p5", SETTLE_S),
            _Step("move", "back", target=rel(FORWARD_M, 0.0)),
            _Step("settle", "p6", SETTLE_S),
            _Step("turn", "oblique", target=oblique(1.0)),
            _Step("settle", "o0", SETTLE_S),
            _Step("move", "fwd", target=rel(FORWARD_M, 0.0)),
            _Step("settle", "o1", SETTLE_S),
            _Step("move", "fwd", target=rel(-FORWARD_M, 0.0)),
            _Step("settle", "o2", SETTLE_S),
            _Step("move", "back", target=rel(-FORWARD_M, 0.0)),
            _Step("settle", "o3", SETTLE_S),
            _Step("move", "back", target=rel(FORWARD_M, 0.0)),
            _Step("settle", "o4", SETTLE_S),
            _Step("turn", "oblique", target=oblique(-1.0)),
            _Step("settle", "q0", SETTLE_S),
            _Step("move", "fwd", target=rel(FORWARD_M, 0.0)),
            _Step("settle", "q1", SETTLE_S),
            _Step("move", "fwd", target=rel(-FORWARD_M, 0.0)),
            _Step("settle", "q2", SETTLE_S),
            _Step("move", "back", target=rel(-FORWARD_M, 0.0)),
            _Step("settle", "q3", SETTLE_S),
            _Step("move", "back", target=rel(FORWARD_M, 0.0)),
            _Step("settle", "q4", SETTLE_S),
        ]
        return steps

    # -- events ----------------------------------------------------------------------------
    def step(self, event: Event) -> DriveCommand | None:
        """Consume one event; the command to send after odometry readings (None otherwise)."""
        if isinstance(event, LaserScan):
            self._on_scan(event)
            return None
        if not isinstance(event, OdometryReading) or self.done:
            return None
        self._on_odometry(event)
        try:
            cmd = self._control(event.t)
        except CalibrationError as exc:
            self.error, self.done = str(exc), True
            cmd = (0.0, 0.0, 0.0)
        self._command = cmd
        return DriveCommand(event.t, *cmd)

    def _on_odometry(self, ev: OdometryReading) -> None:
        o = self.odo
        phi = ev.phi
        if o.phi:
            phi = o.phi[-1] + wrap_angle(ev.phi - o.phi[-1])
        o.t.append(ev.t)
        o.x.append(ev.x)
        o.y.append(ev.y)
        o.phi.append(phi)

    def _on_scan(self, ev: LaserScan) -> None:
        if len(self.odo.t) < 2:
            return
        k = int(np.argmin(np.abs(ev.angles - math.pi / 2)))
        t = ev.t + k * ev.time_increment
        phi = float(np.interp(t, self.odo.t, self.odo.phi))
        left = _side_distance(ev.angles, ev.ranges_m, 1)
        right = _side_distance(ev.angles, ev.ranges_m, -1)
        tilt = _wall_tilt(ev.angles, ev.ranges_m, left) if math.isfinite(left) else math.nan
        ranges = np.asarray(ev.ranges_m, float)
        self._angles = np.asarray(ev.angles, float)
        rate = (
            np.interp(t + 0.05, self.odo.t, self.odo.phi)
            - np.interp(t - 0.05, self.odo.t, self.odo.phi)
        ) / 0.1
        skew = float(rate * ev.time_increment / (ev.angles[1] - ev.angles[0]))
        self.scans.append(_Scan(self._phase, t, phi, ranges, left, right, tilt, skew))

    # -- control ---------------------------------------------------------------------------
    def _pose(self) -> tuple[float, float, float, float]:
        o = self.odo
        return o.t[-1], o.x[-1], o.y[-1], o.phi[-1]

    def _control(self, t: float) -> tuple[float, float, float]:
        while self._i < len(self._steps):
            st = self._steps[self._i]
            if self._start is None:
                self._start = self._pose()
                self._phase = st.label
                self._goal = st.target() if st.target is not None else None
            cmd = self._drive(st, t)
            if cmd is not None:
                return cmd
            self._times[st.label] = (self._start[0], t)
            self._i += 1
            self._start = None
        self._phase = ""
        self._result = self._estimate()
        self.done = True
        return (0.0, 0.0, 0.0)

    def _drive(self, st: _Step, t: float) -> tuple[float, float, float] | None:
        """The command for step ``st`` now, or None once it is complete."""
        t0, x0, y0, phi0 = self._start
        _, x, y, phi = self._pose()
        if st.kind in ("turn", "move") and t - t0 > STEP_LIMIT_S:
            raise CalibrationError(f"the {st.label} step did not finish in {STEP_LIMIT_S} s")
        if st.kind == "settle":
            return (0.0, 0.0, 0.0) if t - t0 < st.amount else None
        if st.kind == "spin":
            return (0.0, 0.0, SPIN_RATE) if phi - phi0 < st.amount else None
        if st.kind == "turn":
            err = self._goal[2] - phi
            if abs(err) < 0.002 and abs(self._command[2]) < 0.06:
                return None
            w = math.copysign(min(TURN_RATE, max(0.03, 1.5 * abs(err))), err)
            return (0.0, 0.0, w)
        # move by (dx, dy) in the robot frame at the step's start heading
        dx, dy, _ = self._goal
        c, s = math.cos(phi0), math.sin(phi0)
        gx, gy = x - x0, y - y0
        ax, ay = c * gx + s * gy, -s * gx + c * gy
        rx, ry = dx - ax, dy - ay
        left = math.hypot(rx, ry)
        if left < 0.002:
            return None
        v = min(MOVE_SPEED, max(0.03, 1.2 * left))
        return (v * rx / left, v * ry / left, 2.0 * (phi0 - phi))

    # -- estimation ------------------------------------------------------------------------
    def _analyse_spin(self) -> None:
        spin = [s for s in self.scans if s.phase == self._spin]
        if len(spin) < 100:
            raise CalibrationError(f"the spin gave {len(spin)} scans; need 100")
        phi = np.array([s.phi for s in spin])
        ranges = np.stack([s.ranges for s in spin])
        self.period = _spin_period(phi, ranges)
        left = np.array([s.left for s in spin])
        first = (phi - phi[0] < self.period) & np.isfinite(left)
        if not first.any() or np.nanmin(left[first]) > MAX_WALL_M:
            raise CalibrationError(f"no wall within {MAX_WALL_M} m of the robot")
        s_theta = self.period / (2 * math.pi)
        walls = []  # (plain fraction, L, heading, d) per face the spin came nearest to
        for i in _nearest_faces(phi, left, first, self.period):
            w, d = _wall_heading(phi - phi[i], left, s_theta)
            if d <= MAX_WALL_M:
                plain = _plain_fraction(phi - phi[i], left, s_theta, w, d)
                walls.append((plain, float(left[i]), w + float(phi[i]), d))
        if not walls:
            raise CalibrationError(f"no wall within {MAX_WALL_M} m of the robot")
        # the nearest wall, not the front of a cabinet or a pillar (too short to be plain)
        plain = [c for c in walls if c[0] >= WALL_PLAIN_MIN] or [max(walls)]
        _, _, self.phi_wall, self.wall_distance = min(plain, key=lambda c: c[1])
        a = wrap_angle((phi - self.phi_wall) / s_theta)
        path = _path_returns(a, left)
        shift = _clear_shift(a, left, self.wall_distance, path)
        first = self._spin == "spin"
        self._move_on = _move_on(path) if shift is None and first else 0.0
        self.shift = 0.0 if shift is None else shift

    def _settled(self, label: str) -> _Stop:
        """The stop ``label``: median L and R, corrected for the floor's tilt at the stop
        (``L + z_L sigma``, ``R - z_L sigma``, sigma fitted to the floor points of all its
        scans at once), and the mean odometry pose. Refused when the wall is not seen or the
        tilt's standard error moves L by more than FLOOR_SE_MAX_M."""
        t0, t1 = self._times[label]
        t0 += SETTLE_SKIP_S
        sel = [s for s in self.scans if s.phase == label and s.t >= t0]
        lefts = np.array([s.left for s in sel])
        rights = np.array([s.right for s in sel])
        lefts, rights = lefts[np.isfinite(lefts)], rights[np.isfinite(rights)]
        t = np.asarray(self.odo.t)
        stop = (t >= t0) & (t <= t1)
        if len(lefts) < 3 or not stop.any():
            raise CalibrationError(f"stop {label!r}: too few scans of the wall")
        sigma, se = _floor_slope(self._angles, np.stack([s.ranges for s in sel]), self.laser_height)
        self.floor_se[label] = self.laser_height * se
        if not self.laser_height * se <= FLOOR_SE_MAX_M:  # NaN too: no floor in sight
            raise CalibrationError(
                f"stop {label!r}: the floor beside the robot is not seen well enough to "
                f"correct for its tilt (standard error {1000 * self.laser_height * se:.1f} mm "
                f"of range, at most {1000 * FLOOR_SE_MAX_M:.1f}): start away from walls and "
                "objects on the floor"
            )
        pose = np.array(
            [np.mean(np.asarray(v)[stop]) for v in (self.odo.x, self.odo.y, self.odo.phi)]
        )
        tilt = self.laser_height * sigma
        right = float(np.median(rights)) - tilt if len(rights) >= 3 else math.nan
        return _Stop(float(np.median(lefts)) + tilt, pose, right)

    def _mount_tilt(self, s_theta: float) -> tuple[float, float]:
        """(d_roll, d_pitch) from the wall lines of the spin (module docstring, 1.)."""
        half = self.period / 2
        spin = [s for s in self.scans if s.phase == self._spin and math.isfinite(s.tilt)]
        phi = np.array([s.phi for s in spin])
        m = np.round((phi - self.phi_wall) / half)
        delta = (phi - (self.phi_wall + m * half)) / s_theta  # true angle from the wall normal
        left = np.array([s.left for s in spin])
        tilt = np.array([s.tilt for s in spin])
        near = np.abs(delta) <= WALL_WINDOW
        odd = (m % 2).astype(bool)
        perp = left * np.cos(delta)
        keep = np.zeros(len(spin), dtype=bool)
        for opposite in (False, True):  # the nearest wall, and the one across the corridor
            sel = near & (odd == opposite)
            if sel.sum() < 10:
                continue
            square = sel & (np.abs(delta) < math.radians(5.0))
            d = np.median(perp[square]) if opposite and square.any() else self.wall_distance
            keep |= sel & (np.abs(perp - d) < 0.05)
        if keep.sum() < 10:
            raise CalibrationError("too few scans of a flat wall during the spin")
        # the scan sweeps while the robot turns: a beam measured earlier by the heading
        # change eps sees the wall at Delta - eps, which adds -kappa tan(Delta) to b
        # (kappa the true heading change per radian of scan angle)
        kappa = np.array([s.skew for s in spin])[keep] / s_theta
        tan = np.tan(delta[keep])
        a = np.column_stack([np.ones(len(tan)), -tan])
        (roll, pitch), *_ = np.linalg.lstsq(a, tilt[keep] + kappa * tan, rcond=None)
        return float(roll), float(pitch)

    def _estimate(self) -> Calibration:
        """Combine the stops (module docstring, 3.-5.)."""
        s_theta = self.period / (2 * math.pi)
        labels = [f"p{i}" for i in range(7)] + [f"{c}{i}" for c in "oq" for i in range(5)]
        stops = {k: self._settled(k) for k in labels}

        # alpha: the beam's angle to the wall normal; theta: the heading's angle to the wall
        alpha1 = (stops["p2"].pose[2] - self.face_heading) / s_theta  # the turn's residual
        deltas = {c: (stops[f"{c}0"].pose[2] - stops["p6"].pose[2]) / s_theta for c in "oq"}
        corridor = _corridor(stops, deltas, alpha1)
        width = None
        if corridor is not None:  # both walls: alpha_1 measured, not the turn's
            alpha1, width = corridor
        d_wall = stops["p2"].left * math.cos(alpha1)

        def moved(a: str, b: str, alpha: float) -> tuple[float, float, float]:
            """(m, odometric dx, dy in the robot frame at a's heading) from stop a to b,
            m = dL cos(alpha) = -D_x sin(theta) the laser's move towards the wall along its
            normal (``alpha`` the beam's angle to the wall normal)."""
            (la, qa, _), (lb, qb, _) = stops[a], stops[b]
            c, s = math.cos(qa[2]), math.sin(qa[2])
            gx, gy = qb[0] - qa[0], qb[1] - qa[1]
            return (lb - la) * math.cos(alpha), c * gx + s * gy, -s * gx + c * gy

        side = [moved("p0", "p1", alpha1), moved("p1", "p2", alpha1)]
        # forward and backward, each there and back; a leg whose far end meets a door or a
        # recess instead of the plain wall is dropped (its m is off the expected one)
        parallel = [
            moved(a, b, alpha1) for a, b in (("p2", "p3"), ("p3", "p4"), ("p4", "p5"), ("p5", "p6"))
        ]
        parallel = _plain(parallel, lambda dl, dx: abs(dl) < PARALLEL_MAX_DL * abs(dx))
        legs = []  # (m, dx odometric, the beam's turn from alpha_1) of the oblique legs
        one_wall = False  # whether a kept angle's heading was taken from the turn alone
        for c in "oq":
            delta = deltas[c]
            # the stop must see the wall where it should (d / cos), not a door or recess
            if abs(stops[f"{c}0"].left * math.cos(alpha1 + delta) - d_wall) > OBLIQUE_SPOT_TOL_M:
                continue
            ends = [(stops[f"{c}{i}"], stops[f"{c}{i + 1}"]) for i in range(4)]
            one = [moved(f"{c}{i}", f"{c}{i + 1}", alpha1 + delta) for i in range(4)]
            odo = [dx for _, dx, _ in one]
            pairs = None if width is None else _corridor_legs(ends, width, alpha1, delta)
            both = pairs is not None
            if not both:  # one wall: the heading taken as it was at the turn's end
                pairs = [(m, delta) for m, _, _ in one]
            # plain wall both ways: the forward and the backward leg see the same |m| per
            # metre and sin(alpha) (a door or recess at either far end breaks the symmetry)
            rate = [
                abs(m / (dx * math.sin(alpha1 + turn)))
                for (m, turn), dx in zip(pairs, odo, strict=True)
            ]
            if max(rate) - min(rate) < OBLIQUE_SYMMETRY / math.tan(OBLIQUE_RAD):
                legs += [(m, dx, turn) for (m, turn), dx in zip(pairs, odo, strict=True)]
                one_wall |= not both
        if not legs:
            raise CalibrationError(NOT_PLAIN)

        left = [leg for leg in legs if leg[2] > 0]
        right = [leg for leg in legs if leg[2] < 0]
        if left and right:
            # both angles on plain wall: theta_1 is where they agree on s_x (an error in
            # theta_1 moves the two the opposite way), no need of the parallel legs
            grid = np.radians(np.linspace(-6.0, 6.0, 1201))
            gap = [abs(_forward_scale(t, left) - _forward_scale(t, right)) for t in grid]
            theta1 = float(grid[int(np.argmin(gap))])
            s_x = _forward_scale(theta1, legs)
            # at the agreement an error e_c of either angle's mean moves s_x by e_c / 2
            s_x_se = 0.5 * math.hypot(_mean_se(theta1, left), _mean_se(theta1, right))
        else:
            theta1, s_x, s_x_se = _one_angle(parallel, legs)
        if not s_x_se <= FORWARD_SE_MAX:
            raise CalibrationError(
                f"the forward scale is not determined well enough (standard error "
                f"{100 * s_x_se:.2f} %, at most {100 * FORWARD_SE_MAX:.2f} %): {NOT_PLAIN}"
            )
        psi = alpha1 - theta1
        s_y = sum(abs(dy) for _, _, dy in side) / sum(
            abs(m) / (math.cos(alpha1) * math.cos(psi)) for m, _, _ in side
        )
        roll, pitch = self._mount_tilt(s_theta)
        return Calibration(
            s_x,
            s_y,
            s_theta,
            roll,
            pitch,
            psi,
            self.wall_distance,
            s_x_se,
            not one_wall,
            self.moved_on,
        )

    def result(self) -> Calibration:
        """The calibration, once ``done`` (raises CalibrationError if it failed)."""
        if self.error is not None:
            raise CalibrationError(self.error)
        if self._result is None:
            raise CalibrationError("the routine has not finished")
        return self._result


def _forward_scale(theta1: float, legs: list) -> float:
    """s_x from oblique legs (m, odometric dx, the beam's turn Delta from alpha_1) for the
    heading-to-wall angle ``theta1`` at the face stop (module docstring, 5.)."""
    true = sum(abs(m / math.sin(theta1 + delta)) for m, _, delta in legs)
    return sum(abs(dx) for _, dx, _ in legs) / true


def _one_angle(parallel: list, legs: list) -> tuple[float, float, float]:
    """(theta_1, s_x, its standard error) when the oblique legs saw the wall at one angle
    only: theta_1 from the parallel legs (dL, odometric dx, dy; there-and-back pairs in
    order, forward then backward), s_x and theta_1 settled by five fixed-point rounds.
    theta_1's error moves s_x by s_x cot(theta_1 + Delta) per radian; its standard error
    is |a - b| / 2 of the forward and the backward pair's headings a and b, a pair being
    one sample (module docstring, 5.); with one pair, CalibrationError(ONE_STRETCH)."""
    if len(parallel) < 4:
        raise CalibrationError(ONE_STRETCH)
    s_x = 1.0
    for _ in range(5):
        theta1 = _heading_to_wall(parallel, s_x)
        s_x = _forward_scale(theta1, legs)
    a, b = (_heading_to_wall(parallel[i : i + 2], s_x) for i in (0, 2))
    theta_se = 0.5 * abs(a - b)
    se = math.hypot(_mean_se(theta1, legs), s_x * theta_se / math.tan(OBLIQUE_RAD))
    return theta1, s_x, se


def _heading_to_wall(parallel: list, s_x: float) -> float:
    """theta_1 from parallel legs (dL, odometric dx, dy): the least-squares fit of
    dL = -D_x sin(theta_1), D_x = dx / s_x (module docstring, 4.)."""
    d = np.array([dx for _, dx, _ in parallel]) / s_x
    dl = np.array([dl for dl, _, _ in parallel])
    return -math.asin(max(-0.5, min(0.5, float(dl @ d / (d @ d)))))


def _mean_se(theta1: float, legs: list) -> float:
    """Standard error of the mean of the oblique legs' own forward scales
    ``|dx| |sin(theta1 + Delta)| / |m|`` (std / sqrt(n); inf for one leg)."""
    s = [abs(dx * math.sin(theta1 + delta) / m) for m, dx, delta in legs]
    return float(np.std(s, ddof=1) / math.sqrt(len(s))) if len(s) > 1 else math.inf


def _corridor(
    stops: dict[str, _Stop], deltas: dict[str, float], alpha1: float
) -> tuple[float, float] | None:
    """(alpha_1, W): the beam's angle to the walls' normal at the face stops and the width
    between the wall and a parallel one across the robot (a corridor), or None where there
    is no such wall (module docstring, 5.). ``W = S cos(alpha1)`` at the face stop
    (``S = L + R``; ``alpha1`` the turn's residual, which W hardly depends on), the beam's
    angle at each oblique angle's first stop ``|alpha_c| = acos(W / S_c)``, and
    ``alpha_1 = mean(alpha_c - Delta_c)``. Refused: nothing to the right at a stop, an
    ``|alpha_c|`` off ``|alpha1 + Delta_c|`` by more than CORRIDOR_ANGLE_TOL (a door or
    recess across), or the two ``alpha_c - Delta_c`` apart by more than CORRIDOR_PARALLEL
    (the walls are not parallel)."""
    if not all(math.isfinite(st.right) for st in stops.values()):
        return None
    face = stops["p2"]
    width = (face.left + face.right) * math.cos(alpha1)
    offsets = []
    for c, delta in deltas.items():
        nominal = alpha1 + delta
        alpha = _beam_angle(stops[f"{c}0"], width, math.copysign(1.0, nominal))
        if abs(alpha - nominal) > CORRIDOR_ANGLE_TOL:
            return None
        offsets.append(alpha - delta)
    if max(offsets) - min(offsets) > CORRIDOR_PARALLEL:
        return None
    return sum(offsets) / len(offsets), width


def _corridor_legs(
    ends: list[tuple[_Stop, _Stop]], width: float, alpha1: float, delta: float
) -> list[tuple[float, float]] | None:
    """One oblique angle's legs measured on both walls of a corridor ``width`` wide
    (module docstring, 5.): per leg (m, the beam's mean angle over the leg less
    ``alpha1``); None if a stop sees nothing to the right or its beam angle is off the
    turned one ``alpha1 + delta`` by more than CORRIDOR_ANGLE_TOL. The far stops' beams meet
    the walls up to a metre along them from the first stop's: a door or a recess there in
    either wall lengthens L + R as a larger angle would, and one on each wall, met by the
    forward leg on one side and the backward on the other, moves n alike both ways, so the
    legs' symmetry does not show it (random:12's twin doors, one on each wall: the forward scale
    1.8 % off with a standard error of 0.06 %)."""
    if not all(math.isfinite(st.right) for pair in ends for st in pair):
        return None
    sign = math.copysign(1.0, alpha1 + delta)
    stops = [st for pair in ends for st in pair]
    if any(
        abs(_beam_angle(st, width, sign) - (alpha1 + delta)) > CORRIDOR_ANGLE_TOL for st in stops
    ):
        return None
    out = []
    for a, b in ends:
        m = 0.5 * (_normal_offset(b, width) - _normal_offset(a, width))
        turn = 0.5 * (_beam_angle(a, width, sign) + _beam_angle(b, width, sign)) - alpha1
        out.append((m, turn))
    return out


def _beam_angle(stop: _Stop, width: float, sign: float) -> float:
    """alpha, the beam's angle to the walls' normal at ``stop``: cos(alpha) = W / (L + R),
    its sign ``sign`` [rad]."""
    return sign * math.acos(min(1.0, width / (stop.left + stop.right)))


def _normal_offset(stop: _Stop, width: float) -> float:
    """n = (L - R) cos(alpha) with cos(alpha) = W / (L + R): the laser's distance to the
    left wall less its distance to the right one, along their normal [m], whatever the
    heading (module docstring, 5.)."""
    return (stop.left - stop.right) * width / (stop.left + stop.right)


def _plain(legs: list, ok: Callable[[float, float], bool]) -> list:
    """The legs (there-and-back pairs) whose both halves pass ``ok(dL, dx)``."""
    pairs = [legs[i : i + 2] for i in range(0, len(legs), 2)]
    kept = [leg for pair in pairs if all(ok(dl, dx) for dl, dx, _ in pair) for leg in pair]
    if not kept:
        raise CalibrationError(NOT_PLAIN)
    return kept


def _left_hits(a: np.ndarray, left: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the spin's left beam met something, (x, y) = L (-sin a, cos a) [m] in the
    face-heading frame (``a`` and ``left`` as for :func:`_clear_shift`; nan without a
    return)."""
    with np.errstate(invalid="ignore"):
        return -left * np.sin(a), left * np.cos(a)


def _path_returns(a: np.ndarray, left: np.ndarray) -> np.ndarray:
    """The spin's returns on the robot's path along the face wall: x [m, robot x at the face
    heading] of the left beam's hits within PATH_HALF_WIDTH_M of y = 0 (:func:`_left_hits`)."""
    x, y = _left_hits(a, left)
    with np.errstate(invalid="ignore"):
        return x[np.isfinite(x) & (np.abs(y) < PATH_HALF_WIDTH_M)]


def _path_clear(path: np.ndarray, x0: float) -> bool:
    """Whether no return of ``path`` (:func:`_path_returns`) lies between the robot and
    0.3 m beyond x0 [m]."""
    lo, hi = min(0.0, x0 - math.copysign(0.3, x0)), max(0.0, x0 + math.copysign(0.3, x0))
    return not np.any((path > lo) & (path < hi))


def _clear_shift(a: np.ndarray, left: np.ndarray, d: float, path: np.ndarray) -> float | None:
    """How far to drive along the wall before the stops [m, robot x at the face heading],
    from the spin: 0 where the walls within the legs' reach look plain, else the shortest
    shift (up to SHIFT_MAX_M) that keeps every spot the stops' beams meet clear of what the
    spin saw off the walls' planes, with a clear path there.

    ``a`` the spin scans' true headings from the face normal, ``left`` their L. At heading
    a the left beam meets (x, y) = L (-sin a, cos a) in the face-heading frame (y towards
    the face wall at y = d, the opposite wall at y = -d_o, d_o the median -y within 5 deg of
    a = pi, none beyond MAX_WALL_M: the floor far out). Off the plane by more than
    WALL_FIT_OUTLIER_M within WALL_PLAIN of a wall's normal (or no return where the wall
    would be within WALL_EXPECT_M) is an obstacle for
    the stops: a cabinet, a pillar, a door, a recess, glass. The stops' beams meet the walls
    within REACH = F cos(D) + (max(d, d_o) + F sin(D)) tan(D) + 0.1 m of the start, F =
    FORWARD_M and D = OBLIQUE_RAD; a shift x0 is clear when no obstacle lies within
    [x0 - REACH, x0 + REACH] and the ``path`` to it is clear (:func:`_path_clear`). None
    where no shift is clear."""
    x, y = _left_hits(a, left)
    back = np.abs(wrap_angle(a - math.pi))
    opposite = (back < math.radians(5.0)) & np.isfinite(left)
    d_o = float(np.median(-y[opposite])) if opposite.any() else math.nan
    if not d_o <= MAX_WALL_M:  # the floor far out, seen by the band's lower beams: no wall
        d_o = math.nan
    bad = []
    for plane, near in ((d, np.abs(a) <= WALL_PLAIN), (-d_o, back <= WALL_PLAIN)):
        if not math.isfinite(plane):
            continue
        expect = plane / np.cos(a)  # L where the wall would be
        with np.errstate(invalid="ignore"):
            off = np.abs(y - plane) > WALL_FIT_OUTLIER_M
        lost = ~np.isfinite(left) & (np.abs(expect) < WALL_EXPECT_M)
        bad.append(np.where(np.isfinite(left), x, -plane * np.tan(a))[near & (off | lost)])
    obstacles = np.concatenate(bad) if bad else np.zeros(0)
    far = max(d, d_o) if math.isfinite(d_o) else d
    reach = (
        FORWARD_M * math.cos(OBLIQUE_RAD)
        + (far + FORWARD_M * math.sin(OBLIQUE_RAD)) * math.tan(OBLIQUE_RAD)
        + 0.1
    )
    for x0 in sorted(np.round(np.arange(-SHIFT_MAX_M, SHIFT_MAX_M + 1e-9, 0.05), 2), key=abs):
        if np.any(np.abs(obstacles - x0) < reach):
            continue
        if x0 == 0.0 or _path_clear(path, x0):
            return float(x0)
    return None


def _move_on(path: np.ndarray) -> float:
    """Where no shift clears the walls (:func:`_clear_shift`): the drive along the wall to a
    second spot, MOVE_ON_M ahead or else behind, whichever ``path`` is clear
    (:func:`_path_clear`); 0 if neither is."""
    return next((x0 for x0 in (MOVE_ON_M, -MOVE_ON_M) if _path_clear(path, x0)), 0.0)


def _nearest_faces(
    phi: np.ndarray, left: np.ndarray, first: np.ndarray, period: float
) -> list[int]:
    """The spin scans (indices, within the first turn ``first``) whose L is the smallest
    within FACE_SEPARATION (odometric, wrapped by ``period``) either side: the headings at
    which the left beam meets a flat face square on (a wall, a cabinet's front, a pillar)."""
    idx = np.flatnonzero(first)
    out = []
    for i in idx:
        gap = np.abs((phi[idx] - phi[i] + period / 2) % period - period / 2)
        near = idx[gap <= FACE_SEPARATION]
        if left[i] <= np.min(left[near]):
            out.append(int(i))
    return out


def _plain_fraction(
    dphi: np.ndarray, left: np.ndarray, s_theta: float, w: float, d: float
) -> float:
    """The fraction of the spin's scans within WALL_PLAIN (true angle) of the face normal
    ``w`` (relative headings ``dphi``, as :func:`_wall_heading`) that see the face's plane
    ``L cos(a - w) = d`` within WALL_FIT_OUTLIER_M: 1 for a plain wall longer than
    2 d tan(WALL_PLAIN) in front of the robot, less for a door, a recess, a glass pane
    (no return) or a face that ends (a cabinet's front, a pillar)."""
    a = wrap_angle(wrap_angle(dphi / s_theta) - w / s_theta)
    sel = np.abs(a) <= WALL_PLAIN
    if not sel.any():
        return 0.0
    with np.errstate(invalid="ignore"):
        on = np.abs(left[sel] * np.cos(a[sel]) - d) < WALL_FIT_OUTLIER_M
    return float(on.mean())


def _wall_heading(dphi: np.ndarray, left: np.ndarray, s_theta: float) -> tuple[float, float]:
    """(odometric heading of the wall normal relative to the spin's smallest L, d [m]),
    from the spin's L within WALL_WINDOW (true angle) of that smallest one (module
    docstring, 1.): a wall at distance d whose normal is at true angle w gives
    ``L = d / cos(a - w)``, so ``1 / L = (cos a cos w + sin a sin w) / d``, linear in
    ``(cos w / d, sin w / d)``, with a = dphi / s_theta wrapped (both turns). Fitted by
    least squares over every scan in the window (a parabola through the few scans at the
    minimum, where L hardly changes, put the heading off by up to 3 deg), twice more
    without the scans more than WALL_FIT_OUTLIER_M off the fit (a door or recess)."""
    a = wrap_angle(dphi / s_theta)  # both turns of the spin
    sel = (np.abs(a) <= WALL_WINDOW) & np.isfinite(left)
    w, d = 0.0, float(np.nanmin(left[sel])) if sel.any() else math.nan
    for _ in range(3):
        if sel.sum() < 5:
            break
        m = np.column_stack([np.cos(a[sel]), np.sin(a[sel])])
        (c, s), *_ = np.linalg.lstsq(m, 1.0 / left[sel], rcond=None)
        w, d = math.atan2(s, c), 1.0 / math.hypot(c, s)
        sel &= np.abs(left - d / np.cos(a - w)) < WALL_FIT_OUTLIER_M
    return w * s_theta, d


def _spin_period(phi: np.ndarray, ranges: np.ndarray) -> float:
    """The odometric turn P after which the range vectors repeat (module docstring, 1.)."""
    two_pi = 2 * math.pi
    grid = np.linspace(PERIOD_SEARCH[0] * two_pi, PERIOD_SEARCH[1] * two_pi, 161)
    costs = np.array([_period_cost(phi, ranges, p) for p in grid])
    k = int(np.nanargmin(costs))
    if 0 < k < len(grid) - 1:
        c0, c1, c2 = costs[k - 1 : k + 2]
        den = c0 - 2 * c1 + c2
        if den > 0:
            return float(grid[k] + 0.5 * (c0 - c2) / den * (grid[1] - grid[0]))
    return float(grid[k])


def _period_cost(phi: np.ndarray, ranges: np.ndarray, period: float) -> float:
    """Median |r(phi + P) - r(phi)| over beams and scans, r interpolated between scans."""
    target = phi + period
    j = np.searchsorted(phi, target) - 1
    ok = (j >= 0) & (j < len(phi) - 1)
    if ok.sum() < 20:
        return math.nan
    i, j = np.flatnonzero(ok), j[ok]
    w = ((target[i] - phi[j]) / (phi[j + 1] - phi[j]))[:, None]
    r = (1 - w) * ranges[j] + w * ranges[j + 1]
    d = np.abs(r - ranges[i])
    return float(np.nanmedian(d))
