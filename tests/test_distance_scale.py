"""The NorthStar's x/y as a measurement of the forward scale (estimation.distance_scale)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.sim.northstar_model import default_fit
from server.core.estimation.distance_scale import DistanceScaleWindow, similarity_scale
from server.core.params import SlamParams

A = np.array(SlamParams().northstar_xy_map).reshape(2, 2)


def _rot(phi: float) -> np.ndarray:
    return np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])


def _visit(n: int, length_m: float, heading: float, start: tuple[float, float]) -> np.ndarray:
    """n true positions (world) along a straight drive of ``length_m`` [m]."""
    u = np.linspace(0.0, length_m, n)[:, None]
    return np.asarray(start) + u * np.array([math.cos(heading), math.sin(heading)])


def _reading(truth: np.ndarray, room_theta: float, rng: np.random.Generator) -> np.ndarray:
    """The NorthStar's x/y of true world positions: the room frame rotated by room_theta
    and shifted, the linear map A, an offset and decimetre noise (as the simulator)."""
    room = (_rot(-room_theta) @ (truth - np.array([3.0, -1.0])).T).T
    noise = rng.normal(0.0, 1.0, truth.shape) * np.array([0.068, 0.139])
    return (A @ room.T).T + np.array([-0.065, 0.074]) + noise


def test_the_default_map_is_the_simulated_sensors_fitted_one():
    np.testing.assert_allclose(A, default_fit().xy_coef[:, 1:3], atol=1e-4)


def test_the_similarity_fit_finds_the_scale_whatever_the_rotation():
    rng = np.random.default_rng(3)
    e = _visit(300, 9.0, 0.4, (1.0, 2.0))
    c_true = 0.97
    q = c_true * (_rot(1.1) @ e.T).T + np.array([5.0, -2.0])
    q += rng.normal(0.0, 0.2, q.shape)
    c, var, resid = similarity_scale(e, q)
    sd = math.sqrt(var)
    assert 0.001 < sd < 0.01
    assert abs(c - c_true) < 3.0 * sd
    assert np.sqrt(np.mean(resid**2)) == pytest.approx(0.2, rel=0.15)
    # the variance is honest: over many noise draws the scale's spread matches it
    cs = [
        similarity_scale(e, c_true * (_rot(1.1) @ e.T).T + rng.normal(0.0, 0.2, e.shape))[0]
        for _ in range(200)
    ]
    assert np.std(cs) == pytest.approx(sd, rel=0.25)


def _window(**kw) -> DistanceScaleWindow:
    return DistanceScaleWindow.from_params(SlamParams(**kw))


def test_a_room_visit_measures_the_ratio_of_true_to_estimated_distance():
    rng = np.random.default_rng(5)
    truth = _visit(250, 8.0, 2.0, (0.0, 0.0))
    stretch = 1.025  # the estimate runs 2.5 % long (a forward scale error)
    est = stretch * truth
    xy = _reading(truth, room_theta=0.7, rng=rng)
    win = _window()
    driven = np.linspace(0.0, 8.0 * stretch, len(truth))
    assert all(
        win.add(tuple(r), tuple(e), d) is None for r, e, d in zip(xy, est, driven, strict=True)
    )
    # no fix any more: the visit ends once the robot drove jump_m past its last fix
    assert win.add(None, tuple(est[-1]), driven[-1] + 1.0) is None
    m = win.add(None, tuple(est[-1]), driven[-1] + 2.0)
    assert m is not None
    assert m.readings >= 240
    assert m.span_m == pytest.approx(8.0 * stretch / math.sqrt(12.0), rel=0.02)
    assert abs(m.ratio - 1.0 / stretch) < 3.0 * math.sqrt(m.variance)
    assert math.sqrt(m.variance) < 0.006
    # ignoring A (the sensor's gains near 0.55) would measure half the distance
    raw = similarity_scale(est, xy)[0]
    assert raw < 0.65


def test_a_jump_into_another_rooms_frame_ends_the_visit_and_a_short_visit_measures_nothing():
    rng = np.random.default_rng(7)
    truth = _visit(200, 6.0, 0.0, (0.0, 0.0))
    xy = _reading(truth, room_theta=0.0, rng=rng)
    win = _window()
    for r, e in zip(xy, truth, strict=True):
        assert win.add(tuple(r), tuple(e), float(e[0])) is None
    # the next reading is in another room's frame, metres away: the first visit ends
    m = win.add((xy[-1, 0] - 4.0, xy[-1, 1]), tuple(truth[-1]), 6.0)
    assert m is not None and abs(m.ratio - 1.0) < 3.0 * math.sqrt(m.variance)
    # that second visit is a single spot: it spreads less than min_span_m, no measurement
    for _ in range(50):
        win.add((xy[-1, 0] - 4.0, xy[-1, 1]), tuple(truth[-1]), 6.0)
    assert win.close() is None
    # a longer minimum span refuses the 6 m visit too (its RMS spread is 1.73 m)
    strict = _window(northstar_scale_min_span_m=2.0)
    for r, e in zip(xy, truth, strict=True):
        strict.add(tuple(r), tuple(e), float(e[0]))
    assert strict.close() is None


def test_the_map_must_be_invertible():
    with pytest.raises(ValueError, match="invertible"):
        SlamParams(northstar_xy_map=(1.0, 2.0, 0.5, 1.0))
