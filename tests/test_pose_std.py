"""The pose estimate's s.d. along and across the travel, and the map colours made of it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.core.mapping.trajectory import PoseStdLog
from server.core.params import Params
from server.core.pipeline import Pipeline
from server.sim.synthetic import corridor_stream
from web.colouring import RAMP, MapStyle


def test_the_covariance_is_split_along_and_across_the_heading() -> None:
    log = PoseStdLog()
    cov = np.diag([4.0, 1.0, 0.01])  # x s.d. 2 m, y s.d. 1 m
    log.append(0.0, 0.0, cov)  # heading +x: along is x
    log.append(1.0, math.pi / 2, cov)  # heading +y: along is y
    c = np.array([[1.0, 0.5, 0.0], [0.5, 1.0, 0.0], [0.0, 0.0, 0.01]])
    log.append(2.0, math.pi / 4, c)  # along the correlated diagonal: 1.5, across 0.5
    np.testing.assert_allclose(log.array[:, 1], [2.0, 1.0, math.sqrt(1.5)])
    np.testing.assert_allclose(log.array[:, 2], [1.0, 2.0, math.sqrt(0.5)])
    np.testing.assert_allclose(log.along_at(np.array([-1.0, 0.5, 5.0])), [2.0, 1.5, math.sqrt(1.5)])
    assert np.isnan(PoseStdLog().along_at(np.array([0.0, 1.0]))).all()


def test_a_copy_is_independent_and_grows_on_its_own() -> None:
    log = PoseStdLog()
    log.append(0.0, 0.0, np.eye(3))
    snap = log.copy()
    for k in range(2000):
        log.append(1.0 + k, 0.0, 4.0 * np.eye(3))
    assert len(snap) == 1 and snap.along_at(np.array([5.0]))[0] == 1.0
    snap.append(9.0, 0.0, 9.0 * np.eye(3))
    assert len(snap) == 2 and len(log) == 2001


@pytest.mark.parametrize("mode", ["increment", "slam"])
def test_along_track_uncertainty_grows_down_a_corridor_with_no_position_fix(mode: str) -> None:
    """Headings correct the heading only: nothing bounds the distance driven, so the s.d.
    along the travel grows with it (a straight corridor, no NorthStar position in use)."""
    params = Params.model_validate({"ekf": {"mode": mode}})
    p = Pipeline(params, chunk_size=10_000)
    for ev in corridor_stream(40.0, beams=129):
        p.step(ev)
    std = p.pose_std.array
    assert len(std) == len(p.trajectory)
    t = std[:, 0]
    early, late = std[t < 5.0, 1].mean(), std[t > 35.0, 1].mean()
    assert late > 2.0 * early > 0.0
    assert np.all(np.diff(std[t > 1.0, 1]) > -1e-6)  # it never shrinks on the way


def test_the_along_track_colours_follow_the_log() -> None:
    log = PoseStdLog()
    log.append(0.0, 0.0, np.zeros((3, 3)))
    log.append(10.0, 0.0, np.diag([0.09, 0.0, 0.0]))  # 0.3 m along at t = 10 s
    style = MapStyle(color_mode="along-track σ", along_max_m=0.3)
    xyz, rng, walls = np.zeros((3, 3)), np.ones(3), np.zeros((0, 2, 3))
    c = style.colors(xyz, np.array([0.0, 10.0, 20.0]), rng, walls, log)
    assert tuple(c[0]) == tuple(RAMP[0]) and tuple(c[1]) == tuple(c[2]) == tuple(RAMP[-1])
    grey = style.colors(xyz, np.zeros(3), rng, walls, None)
    assert (grey == np.array(style.single_rgb, dtype=np.uint8)).all()
    assert style.legend()[2] == "≥ 0.30 m"
