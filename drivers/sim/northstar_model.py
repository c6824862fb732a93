"""The simulated NorthStar 2 sensor: what the detector reports for a true pose.

Frames. A projector (a :class:`NorthStarRoom`) sits in the world at (x, y) [m]; its
NorthStar frame is rotated by ``theta`` [rad] relative to the world. A true world pose
(xw, yw, thw) of the detector becomes, in that frame,

    [xn, yn] = R(-theta) [xw - x, yw - y],   thn = thw - theta.

The sensor reports (x, y, theta) in the NorthStar frame of the nearest room whose reach
(horizontal distance from the projector, ``reach_m``) contains the detector; outside every
room's reach it has no fix (``ok=False``, zeros, 0 spots).

Error model, fitted by least squares to the thesis's 152 readings (drivers/sim/data/
northstar2_calibration_annex_b.csv + northstar2_four_quadrants_table_4_1.csv: a 30 cm grid
around the projector, ceiling calibrations 1.7..2.8 m). With p = (xn, yn) clipped to the
measured area (x -0.6..1.8 m, y -0.9..0.9 m) and h the ceiling height clipped to 1.7..2.8 m:

* heading: ``theta_meas = wrap(thn + b(p, h) + n_theta)``, with the bias field
  ``b = mean_e + c . (phi(p, h) - mean(phi))``, ``phi = [x, y, h, x^2, x y, y^2]`` (centred
  on the CSV's points, so its average over them is exactly the measured mean) and white
  noise ``n_theta ~ N(0, s_theta)``, s_theta the residual s.d. of the fit.
  CSV figures: error mean -6.78 deg, s.d. 9.25 deg, RMS 11.45 deg, worst 24.0 deg.
  Fit: bias field s.d. 7.59 deg over the grid (R^2 = 0.68), residual s.d. 5.36 deg.
* position: an affine map per axis with the ceiling as a regressor,
  ``x_meas = a0 + a1 x + a2 y + a3 (h - 2.25) + n_x`` (likewise y), n ~ N(0, s) with the
  residual s.d. of each axis; x, y are not clipped here (the map extrapolates linearly).
  Fit: x_meas = -0.065 + 0.546 x + 0.042 y - 0.124 (h - 2.25), s_x = 0.068 m;
  y_meas = 0.074 - 0.237 x + 0.538 y + 0.021 (h - 2.25), s_y = 0.139 m. The gains near
  0.55 are the true/measured ratios of about 2, the -0.24 x term in y the sign flips far
  from the projector. RMS xy error over the CSV: 0.711 m measured.
* magnitudes (no data in the thesis, a plausibility model): both spots of the pair read
  ``4000 (1 - 0.75 (d / reach)^2) (1 + 0.05 n)`` counts, d the distance to the projector;
  always above the daemon's 200 threshold inside reach.

Simulated at the CSV's 152 grid points (projector at the origin, the row's ceiling; mean
over seeds 0..9, range in brackets): heading error mean -6.69 deg (-7.04..-6.30) against
-6.78 measured, s.d. 9.14 deg (8.86..9.49) against 9.25, RMS 11.3 deg against 11.4, RMS xy
error 0.72 m (0.72..0.73) against 0.71. The Gaussian noise makes the worst heading error
27..33 deg against 24 measured. tests/test_northstar_model.py checks the 25 % bounds.
Every random element comes from ``numpy.random.Generator(PCG64(seed))``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from typing import Any

import numpy as np

from drivers.angles import wrap_angle
from drivers.ns2_protocol import MIN_SPOT_MAGNITUDE, ROOM_SPOT_IDS, NorthStarError

CSV_FILES = ("northstar2_calibration_annex_b.csv", "northstar2_four_quadrants_table_4_1.csv")
H_REF = 2.25
"""Reference ceiling height [m] the affine position map is centred on."""
MAG_CENTRE = 4000.0
MAG_EDGE_DROP = 0.75
MAG_NOISE = 0.05


@dataclass(frozen=True)
class NorthStarRoom:
    """A projector: room number (3..5), world position x, y [m], NorthStar frame rotation
    theta [rad] relative to the world, ceiling height [m], reach [m] (horizontal radius)."""

    room: int
    x: float
    y: float
    theta: float
    ceiling_m: float
    reach_m: float

    def __post_init__(self) -> None:
        if self.room not in ROOM_SPOT_IDS:
            raise NorthStarError(f"room {self.room} is not one of {sorted(ROOM_SPOT_IDS)}")
        if not self.ceiling_m > 0 or not self.reach_m > 0:
            raise NorthStarError("ceiling_m and reach_m must be positive")

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> NorthStarRoom:
        """From a world file entry ``{"room", "x", "y", "theta_deg", "ceiling_m", "reach_m"}``."""
        try:
            return cls(
                room=int(d["room"]),
                x=float(d["x"]),
                y=float(d["y"]),
                theta=math.radians(float(d["theta_deg"])),
                ceiling_m=float(d["ceiling_m"]),
                reach_m=float(d["reach_m"]),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise NorthStarError(f"bad NorthStar room entry {d!r}: {e}") from e

    def to_frame(self, x: float, y: float, theta: float) -> tuple[float, float, float]:
        """World pose -> pose in this room's NorthStar frame (theta wrapped to (-pi, pi])."""
        c, s = math.cos(self.theta), math.sin(self.theta)
        dx, dy = x - self.x, y - self.y
        return c * dx + s * dy, -s * dx + c * dy, wrap_angle(theta - self.theta)


@dataclass(frozen=True)
class NorthStarMeasurement:
    """What the sensor reports: theta [rad], x, y [m] in the room's NorthStar frame,
    spots used (2 or 0), their magnitudes, the room, and whether there is a fix."""

    theta: float
    x: float
    y: float
    spots_visible: int
    magnitudes: tuple[int, int]
    room: int
    ok: bool


NO_FIX = NorthStarMeasurement(0.0, 0.0, 0.0, 0, (0, 0), 0, False)


@dataclass(frozen=True)
class NorthStarErrorFit:
    """Least-squares fit of the NS2 errors (see module doc); angles in rad, lengths in m."""

    x_range: tuple[float, float]
    y_range: tuple[float, float]
    h_range: tuple[float, float]
    theta_mean: float
    theta_coef: np.ndarray  # (6,) on centred phi
    phi_mean: np.ndarray  # (6,)
    theta_resid_sd: float
    xy_coef: np.ndarray  # (2, 4): rows x, y; columns 1, x, y, h - H_REF
    xy_resid_sd: np.ndarray  # (2,)

    def phi(self, x: np.ndarray, y: np.ndarray, h: np.ndarray) -> np.ndarray:
        """Heading-bias regressors [x, y, h, x^2, xy, y^2] on clipped inputs, shape (n, 6)."""
        x = np.clip(x, *self.x_range)
        y = np.clip(y, *self.y_range)
        h = np.clip(h, *self.h_range)
        return np.column_stack([x, y, h, x * x, x * y, y * y])

    def theta_bias(self, x: np.ndarray, y: np.ndarray, h: np.ndarray) -> np.ndarray:
        """b(p, h) [rad] = mean + c . (phi - mean(phi))."""
        return self.theta_mean + (self.phi(x, y, h) - self.phi_mean) @ self.theta_coef

    def xy_map(self, x: np.ndarray, y: np.ndarray, h: np.ndarray) -> np.ndarray:
        """Noise-free measured (x, y) [m], shape (n, 2)."""
        h = np.clip(h, *self.h_range)
        F = np.column_stack([np.ones_like(x), x, y, h - H_REF])
        return F @ self.xy_coef.T


def load_calibration() -> np.ndarray:
    """The 152 thesis readings in SI: columns h, x_true, y_true, th_true, x_ns2, y_ns2, th_ns2
    (m, rad), from the package's copies of the CSVs."""
    rows = []
    for name in CSV_FILES:
        text = resources.files("drivers.sim").joinpath("data", name).read_text()
        rows.append(np.loadtxt(text.splitlines(), delimiter=",", skiprows=1, ndmin=2))
    a = np.vstack(rows)
    scale = np.array([1e-3, 1e-3, 1e-3, math.pi / 180, 1e-3, 1e-3, math.pi / 180])
    return a * scale


def heading_errors(cal: np.ndarray) -> np.ndarray:
    """wrap(th_ns2 - th_true) [rad] per reading."""
    d = cal[:, 6] - cal[:, 3]
    return wrap_angle(d)


def fit_error_model(cal: np.ndarray) -> NorthStarErrorFit:
    """Fit the heading bias field and the affine position map to calibration rows."""
    h, x, y = cal[:, 0], cal[:, 1], cal[:, 2]
    e = heading_errors(cal)
    base = NorthStarErrorFit(
        x_range=(float(x.min()), float(x.max())),
        y_range=(float(y.min()), float(y.max())),
        h_range=(float(h.min()), float(h.max())),
        theta_mean=float(e.mean()),
        theta_coef=np.zeros(6),
        phi_mean=np.zeros(6),
        theta_resid_sd=0.0,
        xy_coef=np.zeros((2, 4)),
        xy_resid_sd=np.zeros(2),
    )
    phi = base.phi(x, y, h)
    phi_mean = phi.mean(axis=0)
    coef, *_ = np.linalg.lstsq(phi - phi_mean, e - e.mean(), rcond=None)
    resid = e - e.mean() - (phi - phi_mean) @ coef
    theta_sd = float(np.sqrt(resid @ resid / (len(e) - phi.shape[1] - 1)))

    F = np.column_stack([np.ones_like(x), x, y, np.clip(h, *base.h_range) - H_REF])
    meas = cal[:, 4:6]
    xy_coef, *_ = np.linalg.lstsq(F, meas, rcond=None)
    r = meas - F @ xy_coef
    xy_sd = np.sqrt((r * r).sum(axis=0) / (len(e) - F.shape[1]))
    return NorthStarErrorFit(
        x_range=base.x_range,
        y_range=base.y_range,
        h_range=base.h_range,
        theta_mean=base.theta_mean,
        theta_coef=coef,
        phi_mean=phi_mean,
        theta_resid_sd=theta_sd,
        xy_coef=xy_coef.T.copy(),
        xy_resid_sd=xy_sd,
    )


@lru_cache(maxsize=1)
def default_fit() -> NorthStarErrorFit:
    """The fit to the package's CSVs (computed once)."""
    return fit_error_model(load_calibration())


class NorthStarModel:
    """Simulated NS2 readings for true world poses (see module doc for the error model)."""

    def __init__(
        self, rooms: list[NorthStarRoom], seed: int, fit: NorthStarErrorFit | None = None
    ) -> None:
        self.rooms = list(rooms)
        self.fit = fit if fit is not None else default_fit()
        self._rng = np.random.Generator(np.random.PCG64(seed))

    def room_for(self, x: float, y: float) -> NorthStarRoom | None:
        """The nearest room whose reach contains world point (x, y), or None."""
        best: NorthStarRoom | None = None
        best_d = math.inf
        for r in self.rooms:
            d = math.hypot(x - r.x, y - r.y)
            if d <= r.reach_m and d < best_d:
                best, best_d = r, d
        return best

    def measure(self, x: float, y: float, theta: float) -> NorthStarMeasurement:
        """The reading for the TRUE world pose (x, y [m], theta [rad])."""
        room = self.room_for(x, y)
        if room is None:
            return NO_FIX
        xn, yn, thn = room.to_frame(x, y, theta)
        f = self.fit
        n = self._rng.standard_normal(5)
        xa, ya, ha = np.array([xn]), np.array([yn]), np.array([room.ceiling_m])
        th = wrap_angle(thn + float(f.theta_bias(xa, ya, ha)[0]) + f.theta_resid_sd * n[0])
        mx, my = f.xy_map(xa, ya, ha)[0] + f.xy_resid_sd * n[1:3]
        d = math.hypot(xn, yn)
        level = MAG_CENTRE * (1.0 - MAG_EDGE_DROP * (d / room.reach_m) ** 2)
        mags = tuple(
            int(np.clip(round(level * (1.0 + MAG_NOISE * v)), MIN_SPOT_MAGNITUDE + 1, 0xFFFF))
            for v in n[3:5]
        )
        return NorthStarMeasurement(
            th, float(mx), float(my), 2, (mags[0], mags[1]), room.room, True
        )
