"""The map metrics: the position metric sees a map stretched along the corridor, the surface
metric does not (that is why both are reported)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.sim.world import HIT_NONE
from server.sim.metrics import map_error, position_error, world_trajectory_error
from server.sim.simulation import LockstepSimulation


def test_stretched_map_scores_worse_on_position_but_not_on_surface() -> None:
    run = LockstepSimulation(
        "fiee_corridor", "two-pass", 4, noise_free=True, duration_s=40.0, scan_every=2
    ).run()
    pts = np.concatenate([s.hit_points for s in run.scans]).astype(float)
    solid = np.concatenate([s.solid for s in run.scans])
    t = np.concatenate([s.beam_times for s in run.scans])
    keep = solid != HIT_NONE
    pts, solid, t = pts[keep], solid[keep], t[keep]
    heading = run.pose_at(t)[:, 2]
    assert np.ptp(pts[:, 0]) > 10.0  # the run covers more than 10 m of corridor

    exact = position_error(pts, pts, heading)
    assert exact["position"]["p90_m"] == 0.0 and exact["along_track_p90_m"] == 0.0

    # 2 % longer along the corridor (x), about the start
    x0 = run.start[0]
    stretched = pts.copy()
    stretched[:, 0] = x0 + 1.02 * (pts[:, 0] - x0)
    surface = map_error(run.world, stretched, solid)
    position = position_error(stretched, pts, heading)
    assert surface["p90_m"] < 0.005  # walls, floor and ceiling run along x: nothing seen
    assert position["position"]["p90_m"] > 0.15
    assert position["along_track_p90_m"] > 0.99 * position["position"]["p90_m"]  # all along x
    # a sideways shift is seen by both
    shifted = pts + np.array([0.0, 0.05, 0.0])
    assert map_error(run.world, shifted, solid)["median_m"] > 0.02
    side = position_error(shifted, pts, heading)
    assert abs(side["position"]["median_m"] - 0.05) < 1e-6 and side["along_track_p90_m"] < 0.003


def test_world_trajectory_error_compares_as_given_in_metres_and_degrees() -> None:
    """No alignment: a constant 0.3 m offset stays 0.3 m; headings either side of +-pi are
    compared through the wrap (179 deg against -179 deg is 2 deg off, not 358)."""
    t = np.arange(4.0)
    truth = np.column_stack([t, np.zeros(4), np.full(4, math.radians(179.0))])  # x = t m
    xy = truth[:, :2] + [0.0, 0.3]
    xy[3, 1] = 0.5  # the last pose 0.5 m off
    theta = np.full(4, math.radians(-179.0))
    err = world_trajectory_error(t, xy, theta, truth)
    assert err["rms_m"] == pytest.approx(math.sqrt((3 * 0.3**2 + 0.5**2) / 4))
    assert err["max_m"] == pytest.approx(0.5)
    assert err["rms_deg"] == pytest.approx(2.0)
    empty = world_trajectory_error(t[:0], xy[:0], theta[:0], None)
    assert all(math.isnan(v) for v in empty.values())
