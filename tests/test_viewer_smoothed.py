"""The viewer's smoothed trajectory: drawn from the smoother while it runs, redrawn when
an update moves the past, removed when the smoother goes."""

from __future__ import annotations

import numpy as np
import viser

from server.core.params import Params
from server.core.pipeline import Pipeline
from server.sim.synthetic import corridor_stream
from web.scene import TrajectoryLayer
from web.viewer import smoothed_path


def test_no_smoothed_path_without_the_smoother() -> None:
    p = Pipeline(Params().updated({"smoother": {"enabled": False}}), chunk_size=20_000)
    for ev in corridor_stream(2.0):
        p.step(ev)
    assert smoothed_path(p) is None


def test_the_smoothed_path_is_the_smoothers_trajectory() -> None:
    """Odometry that curves by 0.02 rad/m in a straight corridor: the path drawn is the
    smoother's (straightened by the walls), not the filter's, and carries its update count."""
    # the increment filter keeps the drift (slam's walls take it out too)
    params = Params().updated({"ekf": {"mode": "increment"}, "smoother": {"enabled": True}})
    p = Pipeline(params, chunk_size=20_000)
    for ev in corridor_stream(20.0, drift_rad_per_m=0.02):
        p.step(ev)
    p.flush()
    sm = p.smoother
    assert sm is not None and sm.stats.updates > 5
    got = smoothed_path(p)
    assert got is not None
    path, version = got
    assert version == sm.stats.updates
    t = sm.odometry.array[:, 0]
    assert len(path) == len(t)  # fewer readings than the layer's decimation limit
    np.testing.assert_allclose(path, sm.trajectory()[:, 1:3], atol=1e-12)
    ekf = p.trajectory.interpolate(t)[:, :2]
    assert np.abs(path - ekf).max() > 0.05  # the filter's trajectory is another one


def test_a_new_version_redraws_a_trajectory_that_did_not_grow() -> None:
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        layer = TrajectoryLayer(server.scene, "/trajectories/smoothed", (230, 140, 20))
        poses = np.column_stack([np.linspace(0.0, 5.0, 50), np.zeros(50)])
        layer.update(poses, version=1)
        assert layer.handle is not None
        first = layer.handle.points.copy()
        bent = poses + np.array([0.0, 0.3])
        layer.update(bent, version=1)  # same length, same version: not redrawn
        np.testing.assert_array_equal(layer.handle.points, first)
        layer.update(bent, version=2)
        np.testing.assert_allclose(layer.handle.points[:, :, 1], 0.3, atol=1e-6)
        layer.clear()
        assert layer.handle is None
        layer.update(bent, version=2)  # drawn again once its source is back
        assert layer.handle is not None
    finally:
        server.stop()
