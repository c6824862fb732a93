"""The one parameter model: every tunable of the pipeline, with ranges and units.

The REST API (``GET/PATCH /api/params``), the viewer's sliders, the TOML config file and
the recordings all read and write this model. A change is applied as a
:class:`server.core.events.ParamChange` event, so a replay repeats it at the same moment.

All variances are in SI units squared; all angles in radians unless the name says deg.

Validation is strict: a number must be a number (``true`` or ``"0.1"`` is refused, an
integer is accepted where a real is asked for, not the other way round), finite and within
its physical range (a variance is at least :data:`MIN_VARIANCE`); values that only make
sense together are checked together (:func:`cross_field`, e.g. ``laser.min_range_m`` below
``laser.max_range_m``), and such an error names every field involved (``ctx["fields"]``).
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator
from pydantic_core import PydanticCustomError

from drivers.omnidrive import PRESETS, DriveLayout

#: The smallest variance accepted (SI units squared): a standard deviation of 1 micro-unit
#: (1 um, 1 urad); below it the EKF's innovation covariances lose their precision.
MIN_VARIANCE = 1e-12
#: A finite variance (SI units squared) between MIN_VARIANCE and 1e6.
Variance = Annotated[float, Field(ge=MIN_VARIANCE, lt=1e6, allow_inf_nan=False)]
#: An entry of a sensor's linear position map [-].
MapGain = Annotated[float, Field(ge=-10.0, le=10.0, allow_inf_nan=False)]
#: The smallest point noise [m] accepted (0.1 mm; the URG's accuracy is 10 mm).
MIN_SIGMA_M = 1e-4

#: The configuration of every parameter model: strict numbers (no booleans or strings),
#: no NaN or inf (refused as "not a finite number": they never reach the EKF), no unknown
#: keys, immutable.
MODEL_CONFIG = ConfigDict(
    extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False, strict=True
)


def cross_field(ok: bool, fields: tuple[str, ...], message: str) -> None:
    """Raise a validation error naming ``fields`` (of the model validated) unless ``ok``.

    The error's type is ``cross_field`` and its ``ctx["fields"]`` lists the field names,
    so the REST API can name each one (:func:`server.app.api.app._field_errors`).
    """
    if not ok:
        raise PydanticCustomError("cross_field", message, {"fields": list(fields)})


class _Model(BaseModel):
    model_config = MODEL_CONFIG


class FilterParams(_Model):
    """The EKF: motion noise Q, measurement noise R, heading gate and correction mode.

    - ``q_wheel``: variance of each wheel's angular speed [(rad/s)^2], the diagonal of Q.
    - ``q_wheel_rel``: extra variance proportional to the squared wheel speed [-], so that
      Q_i = q_wheel + q_wheel_rel * w_i^2 (slip grows with speed).
    - ``r_x``, ``r_y`` [m^2], ``r_theta`` [rad^2]: diagonal of R (``thesis`` uses all three,
      the other modes only ``r_theta``). The defaults were tuned on the simulator (seeds
      1-10 of fiee_corridor two-pass): a loose 1 m on the odometry position lets the
      thesis mode's NorthStar-corrected heading count.
    - ``heading_gate``: a NorthStar heading whose normalized innovation |nu|/sqrt(S)
      exceeds this many standard deviations is rejected and counted.
    - ``heading_align_readings`` and ``heading_align_distance_m`` [m]: the rotation between
      the NorthStar frame and the start frame is averaged over at least this many valid
      readings spread over at least this distance driven (:mod:`server.core.estimation.heading`).
    - ``heading_window_m`` [m]: in the ``increment`` and ``slam`` modes the readings over
      each window of travel form one heading measurement of variance ``r_theta``
      (their bias is correlated over metres: :mod:`server.core.estimation.heading`); ``thesis``
      fuses
      every reading with ``r_theta``, as the original system did.
    - ``mode``: ``thesis`` (the original system), ``increment`` (odometry increments drive
      the prediction, NorthStar corrects the heading), ``odometry`` (raw odometry, the
      baseline) or ``slam`` (walls as landmarks; the default, with the smoother behind it:
      :class:`SmootherParams`, the configuration that meets README's accuracy targets).
    """

    mode: Literal["thesis", "increment", "odometry", "slam"] = "slam"
    # a JSON list or a tuple (each item strictly a number)
    q_wheel: Annotated[tuple[Variance, Variance, Variance], Field(strict=False)] = (
        0.02,
        0.02,
        0.02,
    )
    q_wheel_rel: float = Field(default=0.002, ge=0.0, le=10.0, allow_inf_nan=False)
    r_x: Variance = 1.0
    r_y: Variance = 1.0
    r_theta: Variance = math.radians(10.0) ** 2
    heading_gate: float = Field(default=3.0, gt=0.0, le=100.0, allow_inf_nan=False)
    heading_align_readings: int = Field(default=20, ge=1, le=1000)
    heading_align_distance_m: float = Field(default=10.0, ge=0.0, le=100.0, allow_inf_nan=False)
    heading_window_m: float = Field(default=1.0, ge=0.0, le=100.0, allow_inf_nan=False)


class LaserMount(_Model):
    """Pose of the laser in the robot frame: translation [m] and roll/pitch/yaw [rad].

    The laser frame has x towards the scanner's front step (AFRT), y towards increasing
    steps, z out of the scanner's top. R = Rz(yaw) Ry(pitch) Rx(roll) maps laser axes to
    robot axes. The default is the thesis's push-broom: pitch -pi/2 turns the laser's x axis
    up, so the scan plane is vertical and perpendicular to travel, beams at +90 deg point
    to the robot's left, at -90 deg to its right.
    """

    x: float = Field(default=0.0, ge=-1.0, le=1.0, allow_inf_nan=False)
    y: float = Field(default=0.0, ge=-1.0, le=1.0, allow_inf_nan=False)
    z: float = Field(default=0.40, ge=0.0, le=2.0, allow_inf_nan=False)
    roll: float = Field(default=0.0, ge=-math.pi, le=math.pi, allow_inf_nan=False)
    pitch: float = Field(default=-math.pi / 2, ge=-math.pi, le=math.pi, allow_inf_nan=False)
    yaw: float = Field(default=0.0, ge=-math.pi, le=math.pi, allow_inf_nan=False)

    def rotation(self) -> np.ndarray:
        """R (3x3), robot <- laser: Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
        cr, sr = math.cos(self.roll), math.sin(self.roll)
        cp, sp = math.cos(self.pitch), math.sin(self.pitch)
        cy, sy = math.cos(self.yaw), math.sin(self.yaw)
        rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        return rz @ ry @ rx

    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous transform robot <- laser."""
        m = np.eye(4)
        m[:3, :3] = self.rotation()
        m[:3, 3] = (self.x, self.y, self.z)
        return m


class LaserParams(_Model):
    """Laser projection: mount, accepted range window [m] and per-beam motion de-skew.

    ``skip_static_scans``: a scan adds no map points when, compared with the last scan that
    did, the robot moved less than ``static_motion_m`` [m], turned less than
    ``static_motion_m / max_range_m`` [rad] (a point at the far end of the window moves less
    than ``static_motion_m``): it stands still; and at most ``static_changed_fraction`` of
    its beams differ (a range changed by more than ``static_range_m``, or a beam that was
    in the range window and is no more, or the reverse). The scan is still recorded and
    still feeds the filter; a person walking through the scan plane changes far more beams
    and is mapped.
    """

    mount: LaserMount = LaserMount()
    min_range_m: float = Field(default=0.02, ge=0.0, le=1.0, allow_inf_nan=False)
    max_range_m: float = Field(default=4.0, gt=0.1, le=10.0, allow_inf_nan=False)
    deskew: bool = True
    skip_static_scans: bool = True
    static_motion_m: float = Field(default=0.005, gt=0.0, le=0.1, allow_inf_nan=False)
    static_range_m: float = Field(default=0.05, gt=0.0, le=1.0, allow_inf_nan=False)
    static_changed_fraction: float = Field(default=0.02, ge=0.0, le=1.0, allow_inf_nan=False)

    @model_validator(mode="after")
    def _window_ordered(self) -> LaserParams:
        cross_field(
            self.min_range_m < self.max_range_m,
            ("min_range_m", "max_range_m"),
            f"min_range_m ({self.min_range_m} m) must be below max_range_m ({self.max_range_m} m)",
        )
        return self


class NavigationParams(_Model):
    """The navigator (:mod:`server.core.navigation`): speeds [m/s, rad/s], IR threshold [m],
    timeouts [s], and how it follows a corridor, gets unstuck and knows it is done.

    - ``ir_max_m``: what an IR sensor that sees nothing reads (the Robotino's: 0.30 m); the
      avoid turn ends when all three front sensors read at least
      min(``ir_threshold_m`` + ``ir_hysteresis_m``, ``ir_max_m``).
    - Corridor following: heading command = corridor axis + clamp(``follow_gain`` x offset
      from the middle, +-``follow_max_correction_rad``); omega = ``heading_gain`` x heading
      error. Walls are the laser's wall-base points no farther than ``wall_max_m`` from the
      robot, kept over the last ``wall_memory_m`` of travel.
    - A turn to a target heading ends within ``turn_tolerance_rad`` of it.
    - No progress: closer than ``stuck_radius_m`` to one spot for ``stuck_timeout_s`` means
      back off ``backoff_distance_m`` at ``backoff_speed`` and turn around.
    - Done: back within ``done_radius_m`` of the start after having been at least
      ``done_excursion_m`` away from it.
    """

    cruise_speed: float = Field(default=0.20, ge=0.0, le=0.8, allow_inf_nan=False)
    turn_rate: float = Field(default=0.8, gt=0.0, le=math.pi, allow_inf_nan=False)
    ir_threshold_m: float = Field(default=0.30, ge=0.04, le=0.30, allow_inf_nan=False)
    ir_hysteresis_m: float = Field(default=0.02, ge=0.0, le=0.2, allow_inf_nan=False)
    ir_max_m: float = Field(default=0.30, ge=0.04, le=1.0, allow_inf_nan=False)
    manual_timeout_s: float = Field(default=0.5, gt=0.0, le=5.0, allow_inf_nan=False)
    stale_timeout_s: float = Field(default=1.0, gt=0.0, le=10.0, allow_inf_nan=False)
    max_speed: float = Field(default=0.8, gt=0.0, le=0.8, allow_inf_nan=False)
    max_omega: float = Field(default=math.pi, gt=0.0, le=math.pi, allow_inf_nan=False)
    follow_gain: float = Field(default=1.0, ge=0.0, le=5.0, description="[rad/m]")
    follow_max_correction_rad: float = Field(default=0.35, ge=0.0, le=1.2)
    heading_gain: float = Field(default=1.5, ge=0.0, le=10.0, description="[1/s]")
    wall_max_m: float = Field(default=2.5, ge=0.3, le=10.0)
    wall_memory_m: float = Field(default=2.0, ge=0.3, le=10.0)
    turn_tolerance_rad: float = Field(default=0.1, ge=0.01, le=0.5)
    stuck_radius_m: float = Field(default=0.35, ge=0.05, le=2.0)
    stuck_timeout_s: float = Field(default=15.0, ge=1.0, le=300.0)
    backoff_distance_m: float = Field(default=0.3, gt=0.0, le=2.0)
    backoff_speed: float = Field(default=0.1, gt=0.0, le=0.8)
    done_radius_m: float = Field(default=1.0, ge=0.1, le=10.0)
    done_excursion_m: float = Field(default=5.0, ge=0.5, le=1000.0)

    @model_validator(mode="after")
    def _within_limits(self) -> NavigationParams:
        cross_field(
            self.cruise_speed <= self.max_speed,
            ("cruise_speed", "max_speed"),
            f"cruise_speed ({self.cruise_speed} m/s) must not exceed max_speed "
            f"({self.max_speed} m/s)",
        )
        cross_field(
            self.turn_rate <= self.max_omega,
            ("turn_rate", "max_omega"),
            f"turn_rate ({self.turn_rate} rad/s) must not exceed max_omega "
            f"({self.max_omega} rad/s)",
        )
        return self


class OdometryScale(_Model):
    """How much the odometry over-reports true motion, per axis (``robotino-slam calibrate``).

    The odometry reports ``forward`` times the true forward distance, ``lateral`` times the
    true sideways distance and ``rotation`` times the true rotation; the pipeline divides
    each odometry increment by them (:class:`server.core.kinematics.OdometryCorrection`).
    1.0 each: uncalibrated.
    """

    forward: float = Field(default=1.0, ge=0.8, le=1.25, allow_inf_nan=False)
    lateral: float = Field(default=1.0, ge=0.8, le=1.25, allow_inf_nan=False)
    rotation: float = Field(default=1.0, ge=0.8, le=1.25, allow_inf_nan=False)


class RobotParams(_Model):
    """The drive layout: a preset or custom rb, rw [m] and gear ratio; the odometry's scale."""

    model: Literal["robotino2", "robotino3", "custom"] = "robotino2"
    rb: float | None = Field(default=None, gt=0.0, le=1.0, allow_inf_nan=False)
    rw: float | None = Field(default=None, gt=0.0, le=0.5, allow_inf_nan=False)
    gear: float | None = Field(default=None, gt=0.0, le=1000.0, allow_inf_nan=False)
    odometry_scale: OdometryScale = OdometryScale()

    @model_validator(mode="after")
    def _custom_complete(self) -> RobotParams:
        missing = tuple(k for k in ("rb", "rw", "gear") if getattr(self, k) is None)
        cross_field(
            self.model != "custom" or not missing,
            ("model", *missing),
            f"robot model 'custom' needs rb, rw and gear ({', '.join(missing)} missing)",
        )
        return self

    def layout(self) -> DriveLayout:
        """The :class:`DriveLayout` this describes (a preset overridden by given values)."""
        if self.model == "custom":
            return DriveLayout(rb=self.rb, rw=self.rw, gear=self.gear)  # type: ignore[arg-type]
        base = PRESETS[self.model]
        return DriveLayout(
            rb=self.rb or base.rb,
            rw=self.rw or base.rw,
            gear=self.gear or base.gear,
            name=base.name,
        )


class LandmarkParams(BaseModel):
    """Landmark detection parameters (nested as ``params.landmarks``)."""

    model_config = MODEL_CONFIG

    extractor: Literal["incremental", "split_merge"] = Field(
        "incremental", description="line extractor: the thesis's incremental fit or split-and-merge"
    )
    k_pp: float = Field(
        0.1, gt=0.0, le=2.0, description="point-to-point gate factor [m per m of range]"
    )
    k_pl: float = Field(
        0.04, gt=0.0, le=1.0, description="point-to-line gate factor [m per m of range]"
    )
    failure_limit: int = Field(
        5, ge=1, le=100, description="consecutive gate failures that end a line [points]"
    )
    k_pp_sweep: float = Field(
        0.2,
        gt=0.0,
        le=2.0,
        description="point-to-point gate factor of a second extraction over the points no "
        "wall took (a turning scan plane's footprints); at most k_pp: none [m per m of range]",
    )
    grow_gap_m: float = Field(
        0.5,
        ge=0.0,
        le=5.0,
        description="a wall grows over the points on its line beyond its ends, each at most "
        "this far past the span so far: a turning scan plane's sparse footprints (0: it does "
        "not grow) [m]",
    )
    grow_occluded_m: float = Field(
        4.0,
        ge=0.0,
        le=20.0,
        description="... or this far across a gap where nothing contradicts the wall (a "
        "cabinet in front of it, a window that returns nothing; 0: no gap is crossed) [m]",
    )
    min_points: int = Field(10, ge=2, le=10000, description="fewest inliers per wall [points]")
    min_length_m: float = Field(1.0, ge=0.0, le=100.0, description="shortest wall [m]")
    corner_angle_min_deg: float = Field(
        30.0, ge=1.0, le=90.0, description="smallest angle between two walls of a corner [deg]"
    )
    corner_gate_m: float = Field(
        0.8, gt=0.0, le=5.0, description="max distance of each wall's end point from a corner [m]"
    )
    corner_reach_m: float = Field(
        0.25,
        gt=0.0,
        le=5.0,
        description="... and an end point of at least one of them lies this close: a "
        "cabinet face that stops short of the wall beside it makes no corner with it [m]",
    )
    corner_min_points: int = Field(
        15,
        ge=2,
        le=10000,
        description="fewest inliers of each of a corner's two walls: a surface seen only "
        "in one sweep of the scan plane (a stair riser) makes no corner [points]",
    )
    corner_merge_m: float = Field(
        0.5,
        ge=0.0,
        le=5.0,
        description="of corners closer than this to each other only the best determined "
        "one is kept (0: all are) [m]",
    )
    merge_angle_deg: float = Field(
        3.0, ge=0.0, le=20.0, description="collinear-wall merge: max angle difference [deg]"
    )
    merge_offset_m: float = Field(
        0.05,
        ge=0.0,
        le=1.0,
        description="collinear-wall merge: max end point offset from the longer wall [m]",
    )
    merge_gap_m: float = Field(
        0.3, ge=0.0, le=10.0, description="collinear-wall merge: max gap along the wall [m]"
    )
    point_sigma_m: float = Field(
        0.01,
        ge=MIN_SIGMA_M,
        le=1.0,
        description="smallest wall-base point noise in covariances [m]",
    )
    wall_elevation_min_deg: float = Field(
        -10.0, ge=-90.0, le=90.0, description="wall-base band: lowest beam elevation [deg]"
    )
    wall_elevation_max_deg: float = Field(
        10.0, ge=-90.0, le=90.0, description="wall-base band: highest beam elevation [deg]"
    )
    ceiling_elevation_min_deg: float = Field(
        75.0, ge=0.0, le=90.0, description="beams at or above this elevation see the ceiling [deg]"
    )
    wall_floor_clearance_m: float = Field(
        0.05,
        ge=-1.0,
        le=1.0,
        description="wall-base band beams whose point lies lower than this above the floor "
        "(robot frame z = 0) hit the floor short of the wall and are left out [m]",
    )

    @model_validator(mode="after")
    def _band_ordered(self) -> LandmarkParams:
        lo, hi = self.wall_elevation_min_deg, self.wall_elevation_max_deg
        cross_field(
            lo < hi,
            ("wall_elevation_min_deg", "wall_elevation_max_deg"),
            f"wall_elevation_min_deg ({lo}) must be below wall_elevation_max_deg ({hi})",
        )
        cross_field(
            hi < self.ceiling_elevation_min_deg,
            ("wall_elevation_max_deg", "ceiling_elevation_min_deg"),
            f"the wall-base band (up to {hi} deg) must end below the ceiling beams "
            f"(from {self.ceiling_elevation_min_deg} deg)",
        )
        return self

    @property
    def wall_band_deg(self) -> tuple[float, float]:
        """The wall-base elevation band (min, max) [deg]."""
        return (self.wall_elevation_min_deg, self.wall_elevation_max_deg)


class SlamParams(BaseModel):
    """Wall-landmark SLAM parameters (to be nested as ``params.slam``)."""

    model_config = MODEL_CONFIG

    point_sigma_m: float = Field(
        0.02, ge=MIN_SIGMA_M, le=1.0, description="wall-base point noise normal to the wall [m]"
    )
    gate_chi2: float = Field(
        9.0, gt=0.0, le=1000.0, description="association gate on h^2/S (chi-square, 1 dof) [-]"
    )
    extent_margin_m: float = Field(
        0.5, ge=0.0, le=20.0, description="a point may lie this far past a wall's known end [m]"
    )
    max_incidence_deg: float = Field(
        75.0,
        ge=0.0,
        le=90.0,
        description="a point only matches walls its beam meets at most this far from the "
        "wall's normal: a beam parallel to a wall cannot hit it (corners) [deg]",
    )
    init_points: int = Field(
        25, ge=3, le=1000, description="unexplained points that start a new wall [points]"
    )
    init_min_length_m: float = Field(
        1.0,
        ge=0.0,
        le=20.0,
        description="shortest line that starts a new wall: shorter runs (a person, a door "
        "leaf, an arc swept while turning) would drag the pose [m]",
    )
    init_max_residual_m: float = Field(
        0.03, gt=0.0, le=1.0, description="largest residual of a new wall's points [m]"
    )
    reobserve_offset_m: float = Field(
        1.0,
        ge=0.0,
        le=10.0,
        description="a new line within this offset of a known wall (and the angle below) is "
        "that wall seen again, whatever the covariance says (loop closure) [m]",
    )
    reobserve_gap_m: float = Field(
        2.0,
        ge=0.0,
        le=20.0,
        description="a new line may start this far past a known wall's end and still be "
        "that wall (a door or a recess between them) [m]",
    )
    reobserve_after_m: float = Field(
        5.0,
        ge=0.0,
        le=1000.0,
        description="the re-observation test by offset and angle alone, and the test of a "
        "growing wall against the others (a loop closure), apply only to walls last seen at "
        "least this far back along the path: a wall seen just now has an honest covariance, "
        "and a line beside it that fails the gate is a cabinet or a pillar [m]",
    )
    reobserve_angle_deg: float = Field(
        10.0, ge=0.0, le=45.0, description="angle limit of the re-observation test [deg]"
    )
    heading_r_scale: float = Field(
        1000.0,
        ge=1.0,
        le=1e6,
        description="NorthStar heading variance in slam mode = r_theta x this: its errors are "
        "biases that change over metres, the walls are the better heading reference [-]",
    )
    drift_std: float = Field(
        0.004,
        ge=0.0,
        le=1.0,
        description="prior s.d. of the odometry's heading drift per metre driven kappa [rad/m]",
    )
    turn_scale_std: float = Field(
        0.03,
        ge=0.0,
        le=1.0,
        description="prior s.d. of the odometry's turn scale error s_turn: a true turn is "
        "(1 + s_turn) times the odometry's [-]",
    )
    distance_scale_std: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="prior s.d. of the odometry's forward scale error s_fwd: a true forward "
        "distance is (1 + s_fwd) times the odometry's; 0 leaves the NorthStar's distances "
        "unused by the filter and the smoother (about 0.03 for a robot whose distance is not "
        "calibrated: README) [-]",
    )
    northstar_xy_map: Annotated[tuple[MapGain, MapGain, MapGain, MapGain], Field(strict=False)] = (
        Field(
            (0.5456, 0.0421, -0.2374, 0.5385),
            description="the NorthStar 2's linear position map A, row by row (A00, A01, A10, A11): "
            "a displacement d in the room frame reads as A d (the thesis's grid readings, "
            "fitted in drivers/sim/northstar_model.py) [-]",
        )
    )
    northstar_scale_min_span_m: float = Field(
        1.0,
        ge=0.0,
        le=100.0,
        description="a room visit measures the forward scale only if the estimated positions "
        "of its NorthStar readings spread this far (RMS about their mean) [m]",
    )
    northstar_scale_jump_m: float = Field(
        1.5,
        gt=0.0,
        le=100.0,
        description="a room visit ends where the NorthStar or the estimated position jumps "
        "this far between readings, or after this far driven without a fix [m]",
    )
    northstar_scale_var_scale: float = Field(
        1.0,
        ge=1.0,
        le=1e6,
        description="a visit's scale variance = its fitted variance x this (the readings' "
        "errors may be correlated) [-]",
    )
    drift_walk: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="random walk of kappa: s.d. growth per sqrt(m) driven [rad/m/sqrt(m)]",
    )
    q_scale: float = Field(
        0.25,
        gt=0.0,
        le=10.0,
        description="slam mode's wheel-speed noise = the pose EKF's Q (q_wheel, q_wheel_rel) "
        "x this: kappa models the systematic drift that Q must cover in the other modes [-]",
    )
    max_walls: int = Field(
        300, ge=1, le=5000, description="walls kept in the state (state size 6 + 2 x this)"
    )

    @model_validator(mode="after")
    def _map_invertible(self) -> SlamParams:
        a00, a01, a10, a11 = self.northstar_xy_map
        det = a00 * a11 - a01 * a10
        cross_field(
            abs(det) >= 1e-3,
            ("northstar_xy_map",),
            f"northstar_xy_map must be invertible (determinant {det:.3g})",
        )
        return self


class SmootherParams(_Model):
    """The factor-graph smoother behind the EKF (:mod:`server.core.estimation.smoother`)."""

    enabled: bool = Field(
        True,
        description="run the smoother beside the EKF (a pipeline's whole run: set it before "
        "the first event; evaluate runs it in the slam mode only)",
    )
    keyframe_m: float = Field(
        0.25, gt=0.0, le=10.0, description="a new keyframe pose after this much travel [m]"
    )
    keyframe_deg: float = Field(
        15.0, gt=0.0, le=180.0, description="... or after this much turn [deg]"
    )
    q_scale: float = Field(
        0.25,
        gt=0.0,
        le=10.0,
        description="odometry factor noise = the pose EKF's wheel noise Q x this [-]",
    )
    drift_std: float = Field(
        0.004,
        ge=0.0,
        le=1.0,
        description="prior s.d. of the odometry's heading drift per metre driven [rad/m]",
    )
    turn_scale_std: float = Field(
        0.01, ge=0.0, le=1.0, description="prior s.d. of the odometry's turn scale error [-]"
    )
    turn_slip_m_per_rad: float = Field(
        0.02,
        ge=0.0,
        le=1.0,
        description="the wheels slip while the robot turns: each odometry factor's "
        "translation s.d. grows by this per radian turned between its keyframes (a body "
        "skidding outward at 0.02-0.06 s x speed x turn rate: 0.8-2.4 cm per radian at "
        "0.4 m/s; a spin about a point up to 1 cm off the centre) [m/rad]",
    )
    distance_scale_std: float = Field(
        0.01, ge=0.0, le=1.0, description="prior s.d. of the odometry's distance scale error [-]"
    )
    close_lag_s: float = Field(
        1.0,
        ge=0.0,
        le=10.0,
        description="a keyframe takes measurements until this long after the next one "
        "began (a scan arrives after odometry has covered it) [s]",
    )
    heading_sigma_deg: float = Field(
        30.0,
        gt=0.0,
        le=180.0,
        description="NorthStar heading s.d. of one ekf.heading_window_m window of travel [deg]",
    )
    huber_k: float = Field(
        1.345, gt=0.0, le=100.0, description="Huber threshold of headings, whitened [-]"
    )
    cauchy_k: float = Field(
        1.0, gt=0.0, le=100.0, description="Cauchy threshold of wall points, whitened [-]"
    )
    wall_min_points: int = Field(
        4, ge=3, le=1000, description="wall-base points of a side a keyframe's segment needs"
    )
    wall_min_length_m: float = Field(
        0.1, ge=0.0, le=10.0, description="shortest segment that observes a wall [m]"
    )
    wall_max_residual_m: float = Field(
        0.03, gt=0.0, le=1.0, description="largest RMS residual of a segment's points [m]"
    )
    point_sigma_m: float = Field(
        0.005,
        gt=0.0,
        le=1.0,
        description="wall-base point noise normal to the wall (a median of the band's beams) [m]",
    )
    point_gate_m: float = Field(
        0.1, gt=0.0, le=10.0, description="a point is on a known wall within this distance [m]"
    )
    extent_margin_m: float = Field(
        0.5, ge=0.0, le=20.0, description="... up to this far past the wall's known end [m]"
    )
    max_incidence_deg: float = Field(
        75.0,
        ge=0.0,
        le=90.0,
        description="... and if its beam meets the wall's normal within this angle [deg]",
    )
    assoc_offset_m: float = Field(
        0.3, gt=0.0, le=10.0, description="a segment is a known wall within this offset [m]"
    )
    assoc_offset_min_m: float = Field(
        0.05,
        gt=0.0,
        le=10.0,
        description="... but within at most this offset of a wall seen just now, growing by "
        "assoc_offset_per_m per metre driven since (a door recess or cabinet front beside a "
        "wall is another surface) [m]",
    )
    assoc_offset_per_m: float = Field(
        0.05, ge=0.0, le=10.0, description="... that growth of the offset gate [m/m]"
    )
    assoc_angle_deg: float = Field(20.0, gt=0.0, le=90.0, description="... and this angle [deg]")
    assoc_gap_m: float = Field(
        2.0,
        ge=0.0,
        le=20.0,
        description="... and at most this far past the wall's known end (a door) [m]",
    )
    loop_min_m: float = Field(
        10.0,
        gt=0.0,
        le=1000.0,
        description="a wall seen again after this much travel closes a loop [m]",
    )
    loop_offset_m: float = Field(
        1.0,
        gt=0.0,
        le=10.0,
        description="a wall started after a known one was last seen, at least loop_min_m of "
        "travel before, is that wall (a loop closed) if its mid-point is within this offset "
        "of the known wall's line (and within the angle and gap below) [m]",
    )
    loop_angle_deg: float = Field(
        10.0, gt=0.0, le=45.0, description="... and its normal within this angle [deg]"
    )
    loop_gap_m: float = Field(
        2.0,
        ge=0.0,
        le=20.0,
        description="... and it begins at most this far past the known wall's end [m]",
    )
    loop_min_length_m: float = Field(
        1.0,
        gt=0.0,
        le=20.0,
        description="... once its points and the known wall's span this far along them (a "
        "door frame's or a door recess's short segments do not close loops) [m]",
    )
    square_sigma_deg: float = Field(
        0.3,
        ge=0.0,
        le=10.0,
        description="walls meet at right angles: a new wall whose direction is within "
        "square_gate_deg of the first wall's or of a right angle to it is tied to that "
        "direction with this s.d. behind a Cauchy; 0 ties none [deg]",
    )
    square_gate_deg: float = Field(
        5.0, gt=0.0, le=45.0, description="... a wall this far off a right angle is left free [deg]"
    )
    edge_sigma_m: float = Field(
        0.04,
        ge=0.0,
        le=1.0,
        description="along-track features: the edge of a surface crossing the scan plane "
        "(a door recess, a cabinet, a pillar) seen again ties the passes along the track; "
        "s.d. of its position along and across the track; 0 uses none [m]",
    )
    edge_min_step_m: float = Field(
        0.08,
        gt=0.0,
        le=1.0,
        description="... an edge is a step of the side's lateral distance of at least this [m]",
    )
    edge_flat_m: float = Field(
        0.02,
        gt=0.0,
        le=1.0,
        description="... between surfaces flat to within this on each side of it [m]",
    )
    edge_gate_m: float = Field(
        0.5,
        gt=0.0,
        le=10.0,
        description="... and is a known edge seen again within this offset along the track [m]",
    )
    relinearize_threshold: float = Field(
        0.01, gt=0.0, le=1.0, description="iSAM2 relinearizes a variable moved this far [-]"
    )
    relinearize_skip: int = Field(
        10,
        ge=1,
        le=1000,
        description="iSAM2 checks which variables to relinearize every this many updates "
        "(keyframes) [-]",
    )
    batch_interval_m: float = Field(
        0.0,
        ge=0.0,
        le=10000.0,
        description="solve the whole graph to its optimum (Levenberg-Marquardt) after each "
        "this much travel, and always at the end of a run; 0: only at the end [m]",
    )
    reproject_m: float = Field(
        0.01,
        ge=0.0,
        le=1.0,
        description="the map follows the smoothed poses: a chunk is re-projected once the "
        "smoother moves one of its points by more than this [m] (bound: pose shift + "
        "laser.max_range_m x heading change)",
    )
    reproject_interval_s: float = Field(
        0.5,
        ge=0.0,
        le=60.0,
        description="the map is compared with the smoothed poses at most this often, in "
        "event time [s] (and at the end of a run)",
    )


class Params(_Model):
    """Every parameter of the pipeline, nested by the part it tunes."""

    ekf: FilterParams = FilterParams()
    laser: LaserParams = LaserParams()
    navigation: NavigationParams = NavigationParams()
    robot: RobotParams = RobotParams()
    landmarks: LandmarkParams = LandmarkParams()
    slam: SlamParams = SlamParams()
    smoother: SmootherParams = SmootherParams()

    def updated(self, changes: dict[str, Any]) -> Params:
        """A new model with the nested partial ``changes`` applied, validated as a whole.

        Raises pydantic's ``ValidationError`` (naming the field) and changes nothing when
        any value is invalid.
        """
        return Params.model_validate(_deep_merge(self.model_dump(), changes))


#: The sections of :class:`Params` the map, the trajectories, the landmarks or the smoother
#: depend on: a change of any of them re-runs the whole event history
#: (:mod:`server.app.retune`). ``ekf`` (Q, R, gates, mode), ``laser`` (mount, range window,
#: de-skew, static scans), ``robot`` (drive layout, odometry scale), ``landmarks`` (the
#: wall-base band feeds the filter in ``slam`` mode and the smoother; a change of the
#: detection's parameters alone re-runs no history, :func:`estimation_changed`, but a
#: re-run puts the whole section in force), ``slam`` and ``smoother``.
#: ``navigation`` is not among them: it steers the robot, and the drive commands it gave
#: are events of the history, replayed as they were.
ESTIMATION_SECTIONS = ("ekf", "laser", "robot", "landmarks", "slam", "smoother")


#: The fields of ``landmarks`` that stepping reads (each scan's wall-base reduction, which
#: the SLAM filter and the smoother observe); the others only steer detection, which runs
#: afresh over the whole map whenever its parameters change
#: (:meth:`server.core.pipeline.Pipeline.fresh_landmarks`).
LANDMARK_INPUT_FIELDS = (
    "wall_elevation_min_deg",
    "wall_elevation_max_deg",
    "ceiling_elevation_min_deg",
    "wall_floor_clearance_m",
)


def estimation_changed(old: Params, new: Params) -> bool:
    """Whether ``new`` differs from ``old`` in what the estimate depends on: a section of
    :data:`ESTIMATION_SECTIONS`, of ``landmarks`` only the :data:`LANDMARK_INPUT_FIELDS`
    (a change of a detection gate alone needs no re-run: the next detection uses it)."""
    if any(getattr(old, s) != getattr(new, s) for s in ESTIMATION_SECTIONS if s != "landmarks"):
        return True
    return any(
        getattr(old.landmarks, f) != getattr(new.landmarks, f) for f in LANDMARK_INPUT_FIELDS
    )


def estimation_override(params: Params) -> dict[str, Any]:
    """The :data:`ESTIMATION_SECTIONS` of ``params`` as a partial update: merged on top of
    a run's first parameters and of every recorded change (``replay --params``'s rule,
    :func:`server.io.replay.retuned`), it puts them in force over the whole run and leaves
    navigation changes as they were made."""
    dump = params.model_dump()
    return {s: dump[s] for s in ESTIMATION_SECTIONS}


def _deep_merge(base: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out
