"""The simulated NorthStar 2: fitted to the thesis CSVs, reproducible, frames and reach."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest

from drivers.ns2_protocol import NorthStarError
from drivers.sim.northstar_model import (
    NO_FIX,
    NorthStarErrorFit,
    NorthStarModel,
    NorthStarRoom,
    default_fit,
    heading_errors,
    load_calibration,
)

#: sha256 of the thesis's NorthStar 2 measurements as shipped in drivers/sim/data.
MEASUREMENTS_SHA256 = {
    "northstar2_calibration_annex_b.csv": (
        "ff8f5301a543976061acec9fe75287cb9dff60948fd597933f457717c5711d05"
    ),
    "northstar2_four_quadrants_table_4_1.csv": (
        "7fcac309dd3ddcdfd29a7ba245940abaff73ce47e896925d5086d33b7b587313"
    ),
}


def test_package_copies_hold_the_152_readings_with_the_seed_notes_figures() -> None:
    cal = load_calibration()
    assert cal.shape == (152, 7)
    e = np.degrees(heading_errors(cal))
    assert e.mean() == pytest.approx(-6.8, abs=0.05)
    assert e.std(ddof=1) == pytest.approx(9.2, abs=0.1)
    assert np.sqrt(np.mean(e**2)) == pytest.approx(11.5, abs=0.1)
    assert np.abs(e).max() == pytest.approx(24.0)
    err = cal[:, 4:6] - cal[:, 1:3]
    assert np.sqrt(np.mean((err**2).sum(axis=1))) == pytest.approx(0.71, abs=0.01)


def simulate_grid(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Simulated readings at every CSV point (projector at the origin, its ceiling)."""
    cal = load_calibration()
    models = {
        h: NorthStarModel([NorthStarRoom(3, 0.0, 0.0, 0.0, h, 5.0)], seed=seed + i)
        for i, h in enumerate(sorted(set(cal[:, 0])))
    }
    meas = [models[r[0]].measure(r[1], r[2], r[3]) for r in cal]
    assert all(m.ok and m.room == 3 and m.spots_visible == 2 for m in meas)
    th = np.array([m.theta for m in meas])
    d = np.arctan2(np.sin(th - cal[:, 3]), np.cos(th - cal[:, 3]))
    xy = np.array([[m.x, m.y] for m in meas]) - cal[:, 1:3]
    return d, xy


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_simulated_grid_reproduces_heading_error_and_rms_xy_within_25_percent(seed: int) -> None:
    cal = load_calibration()
    e = heading_errors(cal)
    d, xy = simulate_grid(seed)
    assert d.mean() == pytest.approx(e.mean(), rel=0.25)
    assert d.std(ddof=1) == pytest.approx(e.std(ddof=1), rel=0.25)
    rms_true = np.sqrt(np.mean(((cal[:, 4:6] - cal[:, 1:3]) ** 2).sum(axis=1)))
    assert np.sqrt(np.mean((xy**2).sum(axis=1))) == pytest.approx(rms_true, rel=0.25)


def test_bias_field_explains_part_of_the_heading_error_and_is_bounded() -> None:
    f = default_fit()
    cal = load_calibration()
    e = heading_errors(cal)
    b = f.theta_bias(cal[:, 1], cal[:, 2], cal[:, 0])
    assert b.mean() == pytest.approx(e.mean(), abs=1e-12)  # centred regressors
    r2 = 1 - np.var(e - b) / np.var(e)
    assert 0.5 < r2 < 0.9
    assert math.degrees(f.theta_resid_sd) == pytest.approx(5.36, abs=0.05)
    # far outside the measured area the field is held at its edge value, not extrapolated
    far = f.theta_bias(np.array([50.0]), np.array([-50.0]), np.array([9.0]))
    edge = f.theta_bias(np.array([1.8]), np.array([-0.9]), np.array([2.8]))
    assert far == pytest.approx(edge)
    # position gains: measured x about 0.55 x_true, y picks up -0.24 x (sign flips far out)
    assert f.xy_coef[0, 1] == pytest.approx(0.546, abs=0.005)
    assert f.xy_coef[1, 1] == pytest.approx(-0.237, abs=0.005)
    assert f.xy_coef[1, 2] == pytest.approx(0.538, abs=0.005)


def test_same_seed_same_readings_other_seed_other_readings() -> None:
    rooms = [NorthStarRoom(3, 1.0, 2.0, 0.3, 2.5, 4.0)]
    poses = [(1.2, 2.1, 0.1), (0.5, 3.0, -2.0), (2.0, 1.0, 3.0)]
    a, b, c = (NorthStarModel(rooms, s) for s in (7, 7, 8))
    ra = [a.measure(*q) for q in poses]
    assert ra == [b.measure(*q) for q in poses]
    assert ra != [c.measure(*q) for q in poses]


def test_outside_every_reach_there_is_no_fix_and_the_nearest_room_wins() -> None:
    rooms = [NorthStarRoom(3, 0.0, 0.0, 0.0, 2.5, 3.0), NorthStarRoom(4, 5.0, 0.0, 0.0, 2.5, 3.0)]
    m = NorthStarModel(rooms, 1)
    assert m.measure(10.0, 0.0, 0.0) == NO_FIX
    assert m.measure(2.5, 2.9, 0.0) == NO_FIX  # 3.83 m from both projectors
    assert NO_FIX.ok is False and NO_FIX.spots_visible == 0 and NO_FIX.magnitudes == (0, 0)
    assert m.measure(2.4, 0.0, 0.0).room == 3
    assert m.measure(2.6, 0.0, 0.0).room == 4


def test_world_pose_is_reported_in_the_rotated_northstar_frame() -> None:
    exact = NorthStarErrorFit(
        x_range=(-10.0, 10.0),
        y_range=(-10.0, 10.0),
        h_range=(1.0, 4.0),
        theta_mean=0.0,
        theta_coef=np.zeros(6),
        phi_mean=np.zeros(6),
        theta_resid_sd=0.0,
        xy_coef=np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]]),
        xy_resid_sd=np.zeros(2),
    )
    room = NorthStarRoom(5, 2.0, 1.0, math.pi / 2, 2.8, 3.0)  # NS x axis = world +y
    m = NorthStarModel([room], 0, fit=exact).measure(2.0, 2.5, math.pi / 2 + 0.2)
    assert (m.x, m.y, m.theta) == pytest.approx((1.5, 0.0, 0.2))
    m = NorthStarModel([room], 0, fit=exact).measure(1.0, 1.0, 0.0)
    assert (m.x, m.y, m.theta) == pytest.approx((0.0, 1.0, -math.pi / 2))


def test_magnitudes_are_above_threshold_inside_reach_and_fall_with_distance() -> None:
    m = NorthStarModel([NorthStarRoom(3, 0.0, 0.0, 0.0, 2.5, 3.0)], 3)
    near = [m.measure(0.1, 0.0, 0.0).magnitudes for _ in range(50)]
    edge = [m.measure(2.95, 0.0, 0.0).magnitudes for _ in range(50)]
    assert min(min(v) for v in near + edge) > 200
    assert np.mean(near) > 2 * np.mean(edge)


def test_room_from_world_json_and_bad_entries() -> None:
    r = NorthStarRoom.from_json(
        {"room": 4, "x": 1.5, "y": -2, "theta_deg": 90, "ceiling_m": 2.7, "reach_m": 3.5}
    )
    assert r == NorthStarRoom(4, 1.5, -2.0, math.pi / 2, 2.7, 3.5)
    with pytest.raises(NorthStarError):
        NorthStarRoom.from_json({"room": 4, "x": 1.5})
    with pytest.raises(NorthStarError):
        NorthStarRoom.from_json(
            {"room": 9, "x": 0, "y": 0, "theta_deg": 0, "ceiling_m": 2.7, "reach_m": 3}
        )
    with pytest.raises(NorthStarError):
        NorthStarRoom(3, 0.0, 0.0, 0.0, -1.0, 3.0)


def test_package_data_are_the_thesis_measurements_unchanged() -> None:
    here = Path(__file__).resolve().parents[1] / "drivers" / "sim" / "data"
    for name, digest in MEASUREMENTS_SHA256.items():
        assert hashlib.sha256((here / name).read_bytes()).hexdigest() == digest, name
