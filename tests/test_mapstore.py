"""The map store: scans kept as measured (millimetre ranges), projection on demand,
re-projection past a threshold, snapshots isolated from later appends and re-projections,
and the pipeline's map following the smoother (and catching up with it)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.core.landmarks.detection import detect
from server.core.mapping.mapstore import MapStore, pose_change
from server.core.mapping.projection import BeamGeometry, robot_to_world
from server.core.params import LaserMount, Params
from server.core.pipeline import REDETECT_POINTS, Pipeline
from server.sim.synthetic import corridor_stream

BEAMS = 200
ANGLES = np.linspace(-2.0, 2.0, BEAMS)
GEOMETRY = BeamGeometry.of(ANGLES, LaserMount().matrix())
DT = 1e-4  # [s] between beams


def _pose(t: np.ndarray) -> np.ndarray:
    """A drive along x at 0.5 m/s turning at 0.2 rad/s: (N, 3)."""
    t = np.asarray(t, dtype=float)
    return np.column_stack([0.5 * t, 0.1 * t, 0.2 * t])


def _fill(store: MapStore, scans: int, poses_at=_pose) -> list[np.ndarray]:
    """Scans every 0.1 s with beams 10.. of ranges 0.5..9.5 m; returns their ranges."""
    rng = np.random.default_rng(3)
    out = []
    beams = np.arange(10, BEAMS)
    for k in range(scans):
        t0 = 0.1 * k
        ranges = rng.uniform(0.02, 9.5, len(beams))
        ts = (t0, t0 + (BEAMS - 1) * DT)
        store.append(k, t0, DT, GEOMETRY, beams, ranges, ts, poses_at(np.array(ts)))
        out.append(ranges)
    return out


def test_ranges_come_back_within_half_a_millimetre_and_points_as_projected() -> None:
    store = MapStore(chunk_size=1_000)  # 190 points a scan: scans split between chunks
    ranges = _fill(store, 12)
    pts = store.project()
    assert len(store) == len(pts) == 12 * 190 and len(store.chunks) == 3
    exact = np.concatenate(ranges)
    assert np.abs(pts.range - exact).max() <= 0.5e-3 + 1e-6  # and float32 rounding
    assert pts.range.dtype == np.float32 and pts.xyz.dtype == np.float32
    np.testing.assert_array_equal(pts.scan, np.repeat(np.arange(12), 190))
    np.testing.assert_array_equal(pts.beam, np.tile(np.arange(10, BEAMS), 12))
    np.testing.assert_allclose(pts.t, pts.scan * 0.1 + pts.beam * DT, rtol=0, atol=1e-12)
    # each beam with the pose interpolated to its time, as projection.robot_to_world does
    p_r = exact[:, None] * GEOMETRY.directions[pts.beam] + GEOMETRY.mount[:3, 3]
    want = robot_to_world(p_r, _pose(pts.t))
    assert np.abs(pts.xyz - want).max() < 0.6e-3  # the range's 0.5 mm, float32 rounding
    # a slice of a chunk is that part of the whole
    part = store.chunks[1].project(150, 400)
    np.testing.assert_array_equal(part.xyz, pts.xyz[1_150:1_400])
    assert store.chunks[0].t_span == (0.0 + 10 * DT, pytest.approx(pts.t[999]))


def test_a_chunk_is_reprojected_only_past_the_threshold() -> None:
    store = MapStore(chunk_size=950)  # 5 scans a chunk, 4 chunks
    _fill(store, 20)
    before = store.project().xyz
    lever = 9.5
    threshold = 0.01

    def shifted(dx: float, dtheta: float = 0.0):
        """The trajectory with chunk 1's scans (0.5 s <= t < 1.0 s) moved."""

        def poses_at(t: np.ndarray) -> np.ndarray:
            p = _pose(t)
            inside = (t >= 0.5) & (t < 1.0)
            p[inside, 0] += dx
            p[inside, 2] += dtheta
            return p

        return poses_at

    versions = [c.version for c in store.chunks]
    assert store.reproject(shifted(0.9 * threshold), threshold, lever).changed == []
    assert store.reproject(shifted(0.0, 0.9 * threshold / lever), threshold, lever).changed == []
    assert [c.version for c in store.chunks] == versions  # nothing moved
    assert store.reproject(shifted(0.0, 1.1 * threshold / lever), threshold, lever).changed == [1]
    assert store.reproject(shifted(0.05), threshold, lever).changed == [1]  # from those poses
    assert [c.projections for c in store.chunks] == [0, 2, 0, 0]
    assert store.chunks[1].version == versions[1] + 2
    after = store.project().xyz
    moved = np.zeros(len(after), dtype=bool)
    moved[950:1900] = True
    np.testing.assert_array_equal(after[~moved], before[~moved])
    np.testing.assert_allclose(after[moved, 0] - before[moved, 0], 0.05, atol=1e-4)
    # the comparison is against the poses kept, not the last ones asked about
    assert store.reproject(shifted(0.05), threshold, lever).changed == []
    assert store.reproject(_pose, threshold, lever).changed == [1]


def test_pose_change_bounds_how_far_a_point_moves() -> None:
    a = np.array([1.0, 2.0, 0.3])
    b = np.array([1.003, 1.996, 0.3 + 0.002])
    assert pose_change(a, b, 4.0) == pytest.approx(0.005 + 4.0 * 0.002)
    p_r = np.array([[3.0, -2.0, 1.0]])  # within 4 m of the robot
    moved = np.linalg.norm(robot_to_world(p_r, b) - robot_to_world(p_r, a))
    assert moved <= pose_change(a, b, math.hypot(3.0, 2.0)) + 1e-6
    wrapped = pose_change(np.array([0.0, 0.0, math.pi - 0.001]), np.array([0, 0, -math.pi]), 1.0)
    assert wrapped == pytest.approx(0.001)


def test_a_snapshot_keeps_its_points_through_appends_and_reprojections() -> None:
    live = MapStore(chunk_size=950)
    _fill(live, 12)  # two full chunks and one with two scans
    snap = live.snapshot()
    points = snap.project().xyz.copy()
    assert snap.chunks[0] is live.chunks[0]  # finished chunks shared, not copied
    assert snap.chunks[2] is not live.chunks[2] and snap.chunks[2].size == 380
    _fill(live, 14)  # appends to the open chunk (scans 0..13 again)
    moved = live.reproject(lambda t: _pose(t) + np.array([0.2, 0.0, 0.0]), 0.01, 9.5).changed
    assert moved == list(range(len(live.chunks)))
    assert snap.chunks[0] is not live.chunks[0]  # replaced, not written
    assert len(snap) == 12 * 190 and len(live) == 26 * 190
    np.testing.assert_array_equal(snap.project().xyz, points)
    assert snap.lineage is live.lineage and MapStore().lineage is not live.lineage


def _drifting_run(reproject_m: float, flush: bool = True) -> Pipeline:
    # the increment filter keeps the drift the smoother takes out (slam's walls take it too)
    params = Params().updated(
        {"ekf": {"mode": "increment"}, "smoother": {"enabled": True, "reproject_m": reproject_m}}
    )
    p = Pipeline(params, chunk_size=20_000)
    for ev in corridor_stream(30.0, drift_rad_per_m=0.02):
        p.step(ev)
    if flush:
        p.flush()
    return p


def test_the_pipelines_map_follows_the_smoother() -> None:
    """Odometry that curves by 0.02 rad/m in a straight corridor: the smoother straightens
    the past with the walls, the map's chunks follow it to within ``reproject_m`` while it
    runs, and take its final poses at the end."""
    p = _drifting_run(0.01, flush=False)
    sm = p.smoother
    assert sm is not None and sm.stats.updates > 10
    assert any(c.projections > 0 for c in p.map.chunks)
    p.flush()
    kept = p.map.project()
    smoothed = p.map.project(poses_at=sm.poses_at)
    filtered = p.map.project(poses_at=p.trajectory.interpolate)
    assert np.abs(kept.xyz - smoothed.xyz).max() <= 0.01
    assert np.abs(kept.xyz - filtered.xyz).max() > 0.1  # the filter's map is another one
    # the walls of the kept map are straight: |y| = 1.2 m within a few centimetres
    wall = np.abs(kept.xyz[:, 2] - 1.0) < 0.5
    assert np.percentile(np.abs(np.abs(kept.xyz[wall, 1]) - 1.2), 90) < 0.05
    assert p.best_trajectory().array[-1, 2] == pytest.approx(sm.trajectory()[-1, 2])
    # a threshold above every change leaves the chunks as first projected, until the end
    # of the run projects every chunk that moved at all with the final poses
    frozen = _drifting_run(1.0, flush=False)
    assert all(c.projections == 0 for c in frozen.map.chunks)
    frozen.flush()
    assert frozen.smoother is not None
    assert all(c.projections == 1 for c in frozen.map.chunks)
    final = frozen.map.project(poses_at=frozen.smoother.poses_at).xyz
    np.testing.assert_array_equal(frozen.map.project().xyz, final)


def test_a_pipeline_that_caught_up_ends_with_the_map_of_one_that_did_not() -> None:
    """A re-tune's re-run (``Pipeline.catch_up``): while it catches up, the map keeps the
    filter's poses and follows no smoother update; leaving it brings every chunk to within
    ``reproject_m`` of the smoothed poses; after the rest of the run and ``flush``, the
    trajectories and the map are bit for bit those of a pipeline that never caught up, and
    of one that caught up to the end (``flush`` ends it: ``evaluate``, ``replay --fast``)."""
    params = Params().updated({"ekf": {"mode": "increment"}, "smoother": {"enabled": True}})
    events = list(corridor_stream(30.0, drift_rad_per_m=0.02))
    cut = len(events) * 2 // 3
    caught, plain = Pipeline(params, chunk_size=20_000), Pipeline(params, chunk_size=20_000)
    caught.catch_up(True)
    for ev in events[:cut]:
        caught.step(ev)
        plain.step(ev)
    sm = caught.smoother
    assert sm is not None and sm.stats.updates > 10
    assert all(c.projections == 0 for c in caught.map.chunks)
    kept = caught.map.project().xyz
    filtered = caught.map.project(poses_at=caught.trajectory.interpolate).xyz
    assert np.abs(kept - filtered).max() < 1e-9
    assert np.abs(kept - caught.map.project(poses_at=sm.poses_at).xyz).max() > 0.1
    caught.catch_up(False)
    assert any(c.projections > 0 for c in caught.map.chunks)
    smoothed = caught.map.project(poses_at=sm.poses_at).xyz
    assert np.abs(caught.map.project().xyz - smoothed).max() <= params.smoother.reproject_m
    for ev in events[cut:]:
        caught.step(ev)
        plain.step(ev)
    to_the_end = Pipeline(params, chunk_size=20_000)
    to_the_end.catch_up(True)
    for ev in events:
        to_the_end.step(ev)
    for p in (caught, plain, to_the_end):
        p.flush()
    for p in (caught, to_the_end):
        np.testing.assert_array_equal(p.trajectory.array, plain.trajectory.array)
        np.testing.assert_array_equal(p.best_trajectory().array, plain.best_trajectory().array)
        np.testing.assert_array_equal(p.map.points(), plain.map.points())
        np.testing.assert_array_equal(p.map.field("t"), plain.map.field("t"))


def test_the_pipelines_landmarks_follow_the_smoother() -> None:
    """The same drive: the walls detected (what the viewer, REST and exports show) lie
    where the smoothed map has them, straight at |y| = 1.2 m, not where the filter placed
    the wall-base points (tilted by degrees); detection runs again once the map follows
    the smoother's last update, though no wall-base point came since."""
    p = _drifting_run(0.01)
    sm = p.smoother
    assert sm is not None
    walls = p.landmarks().walls
    assert len(walls) == 2
    for w in walls:
        assert w.line.rho == pytest.approx(1.2, abs=0.01)
        assert abs(abs(math.degrees(w.line.alpha)) - 90.0) < 0.5
        assert w.line.length_m > 5.5
    filtered = detect(p.wall_base, p.params.landmarks).walls
    assert max(abs(abs(math.degrees(w.line.alpha)) - 90.0) for w in filtered) > 2.0
    final = detect(p.wall_base.replaced(p.trajectory.interpolate, sm.poses_at), p.params.landmarks)
    assert [w.line.rho for w in final.walls] == [w.line.rho for w in walls]  # the last poses


def test_landmarks_are_detected_anew_when_the_map_moved_not_at_every_smoother_update() -> None:
    """A smoother update that re-projects no chunk (``reproject_m`` above every change)
    leaves the last detection current until ``REDETECT_POINTS`` new points come; with a
    threshold of 0 each update that moved the map makes the next read detect anew."""
    events = list(corridor_stream(20.0, drift_rad_per_m=0.02))
    for reproject_m, fresh in ((1.0, True), (0.0, False)):
        params = Params().updated({"smoother": {"enabled": True, "reproject_m": reproject_m}})
        p = Pipeline(params, chunk_size=20_000)
        i = 0
        while p.now < 10.0:
            p.step(events[i])
            i += 1
        sm = p.smoother
        assert sm is not None
        first = p.landmarks()
        updates, points = sm.stats.updates, len(p.wall_base)
        while sm.stats.updates < updates + 2:
            p.step(events[i])
            i += 1
        assert len(p.wall_base) - points < REDETECT_POINTS  # too few points to re-detect
        assert (p.landmarks() is first) is fresh, reproject_m


def test_without_the_smoother_the_map_is_the_filters() -> None:
    p = Pipeline(Params().updated({"smoother": {"enabled": False}}), chunk_size=20_000)
    for ev in corridor_stream(5.0, drift_rad_per_m=0.02):
        p.step(ev)
    p.flush()
    assert all(c.projections == 0 for c in p.map.chunks)
    np.testing.assert_array_equal(
        p.map.points(), p.map.project(poses_at=p.trajectory.interpolate).xyz
    )
    np.testing.assert_array_equal(p.best_trajectory().array, p.trajectory.array)
