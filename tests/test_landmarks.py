"""Walls, corners and ceiling from wall-base sequences (synthetic corridors, real code)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from pydantic import ValidationError

from server.core.landmarks import detection
from server.core.landmarks.detection import Landmarks, detect, intersect, to_geojson, to_json
from server.core.landmarks.line_fit import (
    LineFitError,
    fit_line,
    incremental_segments,
    split_merge_segments,
)
from server.core.landmarks.wall_base import (
    LEFT,
    RIGHT,
    WallBaseError,
    WallBaseSample,
    WallBaseSequences,
    scan_wall_base,
)
from server.core.mapping.projection import RobotFrameScan
from server.core.params import LandmarkParams
from server.sim.landmark_eval import (
    evaluate_landmarks,
    traced_corners,
    true_wall_base,
    visible_corners,
)
from server.sim.synthetic_corridor import (
    L_ROUTE,
    L_TRUE_CORNERS,
    L_TRUE_WALLS,
    L_WALLS,
    cast,
    drive,
    sequences_from,
)


def _line_points(p0, p1, n, noise, rng):
    t = np.linspace(0.0, 1.0, n)[:, None]
    return np.asarray(p0) + t * (np.asarray(p1) - np.asarray(p0)) + rng.normal(0, noise, (n, 2))


@pytest.mark.parametrize(
    ("p0", "p1", "rho", "alpha_deg"),
    [
        ((0.0, 1.0), (5.0, 1.0), 1.0, 90.0),  # along x
        ((2.0, -1.0), (2.0, 6.0), 2.0, 0.0),  # along y: the thesis's y-on-x regression fails here
        ((-3.0, 0.5), (-3.0, -4.0), 3.0, 180.0),  # along y, negative side
        ((0.0, -2.0), (2.0, 0.0), math.sqrt(2.0), -45.0),  # diagonal
    ],
)
def test_tls_fits_walls_of_any_direction(p0, p1, rho, alpha_deg):
    rng = np.random.default_rng(1)
    fit = fit_line(_line_points(p0, p1, 200, 0.005, rng))
    assert fit.rho == pytest.approx(rho, abs=0.003)
    err = (math.degrees(fit.alpha) - alpha_deg + 180.0) % 360.0 - 180.0
    assert abs(err) < 0.2
    assert fit.start == pytest.approx(p0, abs=0.02)
    assert fit.end == pytest.approx(p1, abs=0.02)
    assert np.allclose(fit.cov, fit.cov.T)
    assert np.linalg.eigvalsh(fit.cov).min() > 0.0


def test_tls_covariance_matches_monte_carlo():
    rng = np.random.default_rng(2)
    fits = [fit_line(_line_points((1.0, 0.0), (1.0, 3.0), 60, 0.01, rng)) for _ in range(400)]
    est = np.array([(f.rho, f.alpha) for f in fits])
    emp = np.cov(est.T)
    pred = np.mean([f.cov for f in fits], axis=0)
    assert np.sqrt(np.diag(emp)) == pytest.approx(np.sqrt(np.diag(pred)), rel=0.2)


def test_fit_line_rejects_bad_input():
    with pytest.raises(LineFitError):
        fit_line(np.zeros((1, 2)))
    with pytest.raises(LineFitError):
        fit_line(np.ones((5, 2)))
    with pytest.raises(LineFitError):
        fit_line(np.array([[0.0, 0.0], [np.nan, 1.0]]))


def _straight(n=100, spacing=0.02):
    xy = np.column_stack([np.arange(n) * spacing, np.ones(n)])
    return xy, np.ones(n)


def test_incremental_drops_a_short_outlier_burst_and_keeps_the_line():
    xy, r = _straight()
    xy[40:44, 1] += 0.3  # four consecutive outliers: fewer than the failure limit
    segs = incremental_segments(xy, r, k_pp=0.5, k_pl=0.04, failure_limit=5)
    assert len(segs) == 1
    assert not set(range(40, 44)) & set(segs[0].tolist())
    assert len(segs[0]) == 96


def test_incremental_failure_limit_ends_the_line_and_drops_the_failures():
    xy, r = _straight()
    xy[40:45, 1] += 0.3  # five consecutive outliers end the line
    segs = incremental_segments(xy, r, k_pp=0.5, k_pl=0.04, failure_limit=5)
    assert [s[[0, -1]].tolist() for s in segs] == [[0, 39], [45, 99]]


def test_point_to_point_gate_scales_with_range():
    xy, r = _straight()
    xy[50:, 0] += 0.3  # a 0.3 m gap along the same line
    assert len(incremental_segments(xy, r, k_pp=0.1, k_pl=0.04, failure_limit=1)) == 2
    assert len(incremental_segments(xy, r * 4.0, k_pp=0.1, k_pl=0.04, failure_limit=1)) == 1
    assert len(split_merge_segments(xy, r, k_pp=0.1, k_pl=0.04)) == 2
    assert len(split_merge_segments(xy, r * 4.0, k_pp=0.1, k_pl=0.04)) == 1


def test_split_merge_splits_a_corner_and_merges_collinear_pieces():
    rng = np.random.default_rng(3)
    a = _line_points((0.0, 1.0), (3.0, 1.0), 150, 0.003, rng)
    b = _line_points((3.0, 1.0), (3.0, 4.0), 150, 0.003, rng)[1:]
    xy = np.concatenate([a, b])
    segs = split_merge_segments(xy, np.ones(len(xy)), k_pp=0.1, k_pl=0.02)
    assert len(segs) == 2
    assert abs(int(segs[0][-1]) - 149) <= 2
    for s in segs:
        assert fit_line(xy[s]).rms_m < 0.006


@pytest.mark.parametrize("extractor", ["incremental", "split_merge"])
def test_l_corridor_walls_corners_and_no_false_corner_at_open_doors(extractor):
    seq = sequences_from(drive((0.0, 0.0, 0.0), L_ROUTE), L_WALLS, noise_m=0.005)
    lm = detect(seq, LandmarkParams(extractor=extractor))
    ev = evaluate_landmarks(lm, L_TRUE_WALLS, L_TRUE_CORNERS)
    assert ev["false_corners"] == 0
    assert ev["missed_corners"] == 0
    assert ev["corner_error_max_m"] < 0.02
    assert ev["wall_angle_error_deg_max"] < 0.5
    assert ev["wall_offset_error_m_max"] < 0.02
    # walls along x and along y are both there, as single merged walls
    along_y = [w for w in lm.walls if abs(math.cos(w.line.alpha)) > 0.99]
    along_x = [w for w in lm.walls if abs(math.sin(w.line.alpha)) > 0.99]
    assert sorted(round(w.line.rho, 2) for w in along_y) == [9.0, 11.0]
    assert len(along_x) == 4  # both side walls, each split by its door
    assert len(lm.walls) == 6
    for c in lm.corners:
        assert np.allclose(c.cov, c.cov.T)
        assert np.linalg.eigvalsh(c.cov).min() >= 0.0
        assert math.sqrt(np.trace(c.cov)) < 0.05


def test_without_the_length_gate_the_door_leaf_makes_the_seeds_false_corner():
    seq = sequences_from(drive((0.0, 0.0, 0.0), L_ROUTE), L_WALLS, noise_m=0.005)
    lm = detect(seq, LandmarkParams(extractor="split_merge", min_length_m=0.0))
    ev = evaluate_landmarks(lm, L_TRUE_WALLS, L_TRUE_CORNERS)
    assert ev["false_corners"] >= 1
    hinge = np.array([5.0, 1.0])
    assert min(np.hypot(*(c.xy - hinge)) for c in lm.corners) < 0.05


def test_parallel_walls_make_no_corner_and_gate_rejects_far_intersections():
    rng = np.random.default_rng(4)
    seq = WallBaseSequences()
    left = _line_points((0.0, 1.0), (4.0, 1.0), 200, 0.003, rng)
    right = _line_points((0.0, -1.0), (4.0, -1.02), 200, 0.003, rng)  # near-parallel
    for code, xy in ((LEFT, left), (RIGHT, right)):
        rows = np.column_stack([xy, np.zeros(200), np.ones(200), np.arange(200), np.zeros(200)])
        seq.append_points(code, rows)
    assert detect(seq, LandmarkParams()).corners == []
    # two perpendicular walls 1 m short of meeting: intersection outside a 0.5 m gate
    seq.clear()
    a = _line_points((0.0, 1.0), (3.0, 1.0), 150, 0.003, rng)
    b = _line_points((4.0, 0.0), (4.0, -3.0), 150, 0.003, rng)
    for code, xy in ((LEFT, a), (RIGHT, b)):
        rows = np.column_stack([xy, np.zeros(150), np.ones(150), np.arange(150), np.zeros(150)])
        seq.append_points(code, rows)
    assert detect(seq, LandmarkParams(corner_gate_m=0.5, corner_reach_m=0.5)).corners == []
    wide = LandmarkParams(corner_gate_m=1.5, corner_reach_m=1.5)
    assert len(detect(seq, wide).corners) == 1


@pytest.mark.parametrize("face_gap", [0.0, 0.1, 0.45])
def test_a_cabinet_face_short_of_the_wall_beside_it_makes_no_corner(face_gap):
    # a corridor wall along y = 1 is traced up to x = 5, 0.6 m short of a face crossing
    # the corridor at x = 5.6 (inside the 0.8 m corner gate either way). A face traced up
    # to the wall's line (or nearly: the sparse footprints near a corner) meets it at
    # (5.6, 1); a cabinet's face that stops 0.45 m short of it meets nothing there.
    rng = np.random.default_rng(8)
    seq = WallBaseSequences()
    wall = _line_points((0.0, 1.0), (5.0, 1.0), 250, 0.003, rng)
    face = _line_points((5.6, 1.0 - face_gap), (5.6, -1.0), 100, 0.003, rng)
    for code, xy in ((LEFT, wall), (RIGHT, face)):
        n = len(xy)
        rows = np.column_stack([xy, np.zeros(n), np.ones(n), np.arange(n), np.zeros(n)])
        seq.append_points(code, rows)
    corners = detect(seq, LandmarkParams()).corners
    if face_gap > LandmarkParams().corner_reach_m:
        assert corners == []
        # with the reach as wide as the gate it is the false corner it was
        assert len(detect(seq, LandmarkParams(corner_reach_m=0.8)).corners) == 1
    else:
        assert len(corners) == 1
        assert np.hypot(*(corners[0].xy - (5.6, 1.0))) < 0.02


def test_intersection_covariance_matches_monte_carlo():
    rng = np.random.default_rng(5)
    pts, fits = [], []
    for _ in range(300):
        a = fit_line(_line_points((0.0, 1.0), (3.0, 1.0), 50, 0.01, rng))
        b = fit_line(_line_points((3.5, 1.5), (3.5, 4.0), 50, 0.01, rng))
        p, cov = intersect(a, b)
        pts.append(p)
        fits.append(cov)
    emp = np.sqrt(np.diag(np.cov(np.array(pts).T)))
    pred = np.sqrt(np.diag(np.mean(fits, axis=0)))
    assert emp == pytest.approx(pred, rel=0.25)
    assert np.mean(pts, axis=0) == pytest.approx([3.5, 1.0], abs=0.005)


def _vertical_scan(
    y_left=1.0, y_right=-1.2, ceiling=2.5, laser_z=0.4, n=513, floor=False, max_range=10.0
):
    """A cross-section scan: beams over 180 deg from the right horizontal to the left one;
    with ``floor``, over 240 deg (down to -30 deg elevation each side, as a Hokuyo's) and
    a floor at z = 0 between the walls."""
    below = math.radians(30.0) if floor else 0.0
    beta = np.linspace(-below, math.pi + below, n)
    d = np.stack([np.zeros(n), -np.cos(beta), np.sin(beta)], axis=1)  # robot frame, x fwd
    walls = np.array([[y_right, laser_z - 1, y_right, ceiling], [y_left, ceiling, y_left, -1.0]])
    walls = np.vstack([walls, [[y_right, ceiling, y_left, ceiling]]])
    if floor:
        walls = np.vstack([walls, [[y_right, 0.0, y_left, 0.0]]])
    _, r = cast(np.tile([0.0, laser_z], (n, 1)), d[:, 1:], walls, max_range=max_range)
    pts = np.column_stack([np.zeros(n), d[:, 1] * r, laser_z + d[:, 2] * r])
    elev = np.where(beta <= math.pi / 2, beta, math.pi - beta)
    side = np.where(d[:, 1] > 1e-9, LEFT, np.where(d[:, 1] < -1e-9, RIGHT, 0))
    return pts, r, elev, side


def _robot_frame(pts, r, elev, side):
    """The scan's beams with a finite range, as the pipeline hands them to the reduction."""
    ok = np.flatnonzero(np.isfinite(r))
    return RobotFrameScan(ok, r[ok], 0.001 * ok, pts[ok], elev[ok], side[ok])


def test_wall_base_selection_and_ceiling_from_a_vertical_scan():
    pts, r, elev, side = _vertical_scan()
    r[3] = np.nan  # a dropout inside the band must not matter
    pts[5, 1] = -0.3  # nor one stray in-band beam
    sample = scan_wall_base(_robot_frame(pts, r, elev, side), (-10.0, 10.0), 75.0, 0.05)
    assert sample.sides.tolist() == [LEFT, RIGHT]
    (pl, pr), (rl, rr) = sample.points, sample.ranges_m
    assert pl[1] == pytest.approx(1.0, abs=1e-9)
    assert pr[1] == pytest.approx(-1.2, abs=1e-9)
    assert rl == pytest.approx(1.0, abs=0.01)
    assert rr == pytest.approx(1.2, abs=0.01)
    # each point's time is the median time of its side's in-band beams
    in_band = np.flatnonzero((np.abs(elev) <= math.radians(10)) & np.isfinite(r))
    right_beams = in_band[side[in_band] == RIGHT]
    assert sample.times[1] == pytest.approx(0.001 * np.median(right_beams))
    assert sample.ceiling_z == pytest.approx(2.5, abs=1e-9)
    narrow = scan_wall_base(_robot_frame(pts, r, elev, side), (40.0, 41.0), 75.0, 0.05)
    assert LEFT in narrow.sides.tolist()
    none = scan_wall_base(_robot_frame(pts, np.full_like(r, np.nan), elev, side), (-6, 6), 75, 0)
    assert none.points.shape == (0, 3) and none.ceiling_z is None
    with pytest.raises(WallBaseError):
        scan_wall_base(_robot_frame(pts, r, elev, side), (10.0, -10.0), 75.0, 0.05)


def test_floor_returns_in_the_band_are_not_wall_base():
    # the right wall 1.2 m away: all band beams hit it; the left one 8 m away, out of the
    # laser's 5.6 m reach: the band's only left returns are the floor's, 2.3-5.6 m out
    # (as when the scan plane sweeps along a corridor while the robot turns)
    pts, r, elev, side = _vertical_scan(y_left=8.0, floor=True, max_range=5.6)
    rf = _robot_frame(pts, r, elev, side)
    floor_left = (side[rf.beams] == LEFT) & (np.abs(rf.elevations) <= math.radians(10))
    assert floor_left.any() and np.abs(rf.points[floor_left, 2]).max() < 1e-9
    kept = scan_wall_base(rf, (-10.0, 10.0), 75.0, 0.05)
    assert kept.sides.tolist() == [RIGHT]
    assert kept.points[0, 1] == pytest.approx(-1.2, abs=1e-9)
    # without the clearance the floor's median became a "wall" point in mid-floor
    mixed = scan_wall_base(rf, (-10.0, 10.0), 75.0, -1.0)
    assert mixed.sides.tolist() == [LEFT, RIGHT]
    assert 2.3 < mixed.points[0, 1] < 5.6 and mixed.points[0, 2] == pytest.approx(0.0, abs=1e-9)


def test_sequences_grow_in_chunks_and_give_ceiling_with_spread():
    seq = WallBaseSequences(chunk_rows=7)
    rng = np.random.default_rng(6)
    for i in range(30):
        pts, r, elev, side = _vertical_scan(ceiling=2.5 + rng.normal(0, 0.01))
        if i % 10 == 0:  # a recessed lamp: the ceiling sample is 0.3 m higher
            pts[elev > math.radians(75), 2] += 0.3
        sample = scan_wall_base(_robot_frame(pts, r, elev, side), (-10.0, 10.0), 75.0, 0.05)
        seq.append_sample(0.1 * i, sample, np.array([0.05 * i, 0.0, 0.0]))
    left = seq.side(LEFT)
    assert left.shape == (30, 6)
    assert left[:, 0] == pytest.approx(0.05 * np.arange(30))
    assert left[:, 4].tolist() == list(range(30))
    assert seq.n_scans == 30 and len(seq) == 60
    ceil = detect(seq, LandmarkParams()).ceiling
    assert ceil is not None and ceil.n_scans == 30
    assert ceil.height_m == pytest.approx(2.5, abs=0.01)
    assert 0.003 < ceil.spread_m < 0.03
    seq.clear()
    assert len(seq) == 0 and detect(seq, LandmarkParams()) == Landmarks([], [], None)


def _curving(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    return np.column_stack([0.3 * t, 0.05 * t**2, 0.1 * t])


def _level(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    return np.column_stack([0.31 * t, 0.01 + 0.0 * t, -0.02 + 0.0 * t])


def _sequences(poses_at) -> WallBaseSequences:
    """Twenty scans of two wall-base points each (robot frame), each point at its own
    time, placed with ``poses_at``."""
    seq = WallBaseSequences(chunk_rows=8)
    for i in range(20):
        t = 0.1 * i + np.array([0.01, 0.04])
        sample = WallBaseSample(
            points=np.array([[0.1, 1.2, 0.3], [0.12, -0.9, 0.31]]),
            ranges_m=np.array([1.21, 0.91]),
            sides=np.array([LEFT, RIGHT]),
            times=t,
            ceiling_z=2.5 + 0.01 * i,
        )
        seq.append_sample(0.1 * i, sample, poses_at(t))
    return seq


def test_wall_base_points_are_placed_again_with_another_trajectory():
    """Re-placing points placed with one trajectory gives the points the other trajectory
    places, at each point's own time; nothing else changes, the original neither."""
    placed = _sequences(_curving)
    before = {code: placed.side(code).copy() for code in (LEFT, RIGHT)}
    moved = placed.replaced(_curving, _level)
    direct = _sequences(_level)
    for code in (LEFT, RIGHT):
        np.testing.assert_allclose(moved.side(code), direct.side(code), rtol=0, atol=1e-12)
        np.testing.assert_array_equal(placed.side(code), before[code])
        assert np.abs(moved.side(code)[:, :2] - before[code][:, :2]).max() > 0.1
    np.testing.assert_array_equal(moved.ceiling(), placed.ceiling())
    assert moved.n_scans == placed.n_scans == 20
    assert placed.side(LEFT)[3, 5] == pytest.approx(0.31)  # each point's time is kept


def test_params_have_ranges_and_a_consistent_band():
    assert LandmarkParams().failure_limit == 5
    with pytest.raises(ValidationError):
        LandmarkParams(k_pp=0.0)
    with pytest.raises(ValidationError):
        LandmarkParams(extractor="hough")
    with pytest.raises(ValidationError):
        LandmarkParams(wall_elevation_min_deg=5.0, wall_elevation_max_deg=-5.0)
    schema = LandmarkParams.model_json_schema()["properties"]
    assert "[m per m of range]" in schema["k_pp"]["description"]


def test_json_and_geojson_serialise_every_landmark():
    seq = sequences_from(drive((0.0, 0.0, 0.0), L_ROUTE), L_WALLS)
    lm = detect(seq, LandmarkParams())
    doc = json.loads(json.dumps(to_json(lm)))
    assert len(doc["walls"]) == 6 and len(doc["corners"]) == 2
    assert doc["ceiling"] is None
    gj = json.loads(json.dumps(to_geojson(lm)))
    assert gj["type"] == "FeatureCollection"
    kinds = [f["properties"]["kind"] for f in gj["features"]]
    assert kinds.count("wall") == 6 and kinds.count("corner") == 2
    line = next(f for f in gj["features"] if f["geometry"]["type"] == "LineString")
    assert len(line["geometry"]["coordinates"]) == 2
    assert {
        f["properties"]["label"] for f in gj["features"] if f["properties"]["kind"] == "corner"
    } == {"C0", "C1"}


def test_evaluation_counts_false_and_missed_corners():
    seq = sequences_from(drive((0.0, 0.0, 0.0), L_ROUTE), L_WALLS)
    lm = detect(seq, LandmarkParams())
    shifted = L_TRUE_CORNERS + np.array([[0.0, 0.0], [0.0, 2.0]])
    ev = evaluate_landmarks(lm, L_TRUE_WALLS, shifted)
    assert ev["false_corners"] == 1 and ev["missed_corners"] == 1
    ev = evaluate_landmarks(lm, L_TRUE_WALLS, np.vstack([L_TRUE_CORNERS, [[0.0, 5.0]]]))
    assert ev["false_corners"] == 0 and ev["missed_corners"] == 1
    tilted = L_TRUE_WALLS.copy()
    tilted[0] = [-1.0, 1.0, 5.0, 1.0 + 6.0 * math.tan(math.radians(2.0))]
    ev = evaluate_landmarks(lm, tilted, L_TRUE_CORNERS)
    assert ev["wall_angle_error_deg_max"] == pytest.approx(2.0, abs=0.1)
    empty = evaluate_landmarks(Landmarks([], [], None), L_TRUE_WALLS, L_TRUE_CORNERS)
    assert empty["corner_error_max_m"] is None and empty["missed_corners"] == 2


def test_scan_wall_base_from_real_laser_scans_through_the_default_mount():
    from server.core.events import LaserScan, OdometryReading
    from server.core.landmarks.wall_base import scan_wall_base
    from server.core.mapping.projection import BeamGeometry, scan_in_robot_frame
    from server.core.params import LaserParams
    from server.sim.synthetic import corridor_stream

    lp = LaserParams()
    mount = lp.mount.matrix()
    geometry = None
    p = LandmarkParams()
    seq = WallBaseSequences()
    pose = (0.0, 0.0, 0.0)
    for ev in corridor_stream(30.0, half_width=1.2, ceiling=3.0):
        if isinstance(ev, OdometryReading):
            pose = (ev.x, ev.y, ev.phi)
        elif isinstance(ev, LaserScan):
            if geometry is None or not geometry.fits(ev.angles, mount):
                geometry = BeamGeometry.of(ev.angles, mount)
            rf = scan_in_robot_frame(ev, geometry, lp.min_range_m, lp.max_range_m)
            sample = scan_wall_base(
                rf, p.wall_band_deg, p.ceiling_elevation_min_deg, p.wall_floor_clearance_m
            )
            assert sorted(sample.sides.tolist()) == [RIGHT, LEFT]
            assert np.abs(sample.points[:, 1]).tolist() == pytest.approx([1.2, 1.2], abs=1e-6)
            seq.append_sample(ev.t, sample, np.array(pose))
    lm = detect(seq, p)
    assert sorted(round(w.line.rho * math.sin(w.line.alpha), 3) for w in lm.walls) == [-1.2, 1.2]
    assert [w.line.length_m for w in lm.walls] == pytest.approx([5.98, 5.98], abs=1e-6)
    assert lm.ceiling is not None and lm.ceiling.height_m == pytest.approx(3.0, abs=1e-6)
    assert lm.corners == []
    with pytest.raises(WallBaseError):
        seq.append_sample(0.0, sample, np.zeros((3, 3)))


def test_visible_corners_are_those_a_scan_plane_sweeps_within_range():
    poses = drive((0.0, 0.0, 0.0), L_ROUTE)
    corners = np.vstack([L_TRUE_CORNERS, [[-1.0, 1.0], [5.0, 6.0]]])  # behind start; far off
    vis = visible_corners(corners, poses, max_range_m=4.0)
    assert vis.tolist() == L_TRUE_CORNERS.tolist()
    assert visible_corners(corners, poses[:0]).shape == (0, 2)
    assert visible_corners(corners, poses, mask=True).tolist() == [True, True, False, False]


def _rows(p0, p1, n, scan0=0, range_m=1.0):
    """Wall-base rows [x, y, z, range, scan, t] along p0 -> p1, one per scan."""
    xy = _line_points(p0, p1, n, 0.0, np.random.default_rng(0))
    scan = np.arange(scan0, scan0 + n, dtype=float)
    return np.column_stack([xy, np.zeros(n), np.full(n, range_m), scan, 0.1 * scan])


def test_a_fast_turn_sweeps_the_wall_ahead_sparsely_and_the_grown_wall_reaches_the_corner():
    # turning at 0.1 rad per scan (1 rad/s), the scan plane sweeps the wall ahead with
    # footprints wider apart than k_pp * r: the gate alone ends that wall > 0.8 m short of
    # the outer corner
    poses = drive((0.0, 0.0, 0.0), L_ROUTE, step_rad=0.1)
    seq = sequences_from(poses, L_WALLS, noise_m=0.005)
    ev = evaluate_landmarks(
        detect(seq, LandmarkParams(grow_gap_m=0.0)), L_TRUE_WALLS, L_TRUE_CORNERS
    )
    assert ev["missed_corners"] == 1
    ev = evaluate_landmarks(detect(seq, LandmarkParams()), L_TRUE_WALLS, L_TRUE_CORNERS)
    assert ev["missed_corners"] == 0 and ev["false_corners"] == 0
    assert ev["corner_error_max_m"] < 0.02


def test_the_same_corner_from_two_passes_a_little_apart_is_one_corner():
    # the second pass saw the wall 0.12 m off the first (beyond merge_offset_m): two walls,
    # and each meets the end wall
    seq = WallBaseSequences()
    seq.append_points(
        LEFT,
        np.vstack([_rows((0.0, 1.0), (9.0, 1.0), 200), _rows((9.0, 1.0), (9.0, 5.0), 100, 200)]),
    )
    seq.append_points(RIGHT, _rows((0.0, 1.12), (8.9, 1.12), 150, 300))
    assert len(detect(seq, LandmarkParams(corner_merge_m=0.0)).corners) == 2
    (corner,) = detect(seq, LandmarkParams()).corners
    assert corner.xy == pytest.approx([9.0, 1.0], abs=0.01)  # the longer, better fitted wall's


def test_a_surface_seen_in_one_sweep_makes_no_corner():
    # a stair riser across the corridor's end, 13 footprints of one sweep of the scan plane
    seq = WallBaseSequences()
    seq.append_points(LEFT, _rows((0.0, 1.0), (5.0, 1.0), 200))
    seq.append_points(RIGHT, _rows((5.4, 0.9), (5.4, -1.0), 13, 200, 2.0))
    assert len(detect(seq, LandmarkParams(corner_min_points=10)).corners) == 1
    assert detect(seq, LandmarkParams()).corners == []


#: A corridor along +x (walls y = -1 and y = 1, 0 <= x <= 10, end wall x = 10) with a spur
#: to -y (opening 4 <= x <= 6, its side walls x = 4 and x = 6 down to y = -5).
T_WALLS = np.array(
    [
        [0.0, -1.0, 4.0, -1.0],
        [6.0, -1.0, 10.0, -1.0],
        [4.0, -1.0, 4.0, -5.0],
        [6.0, -1.0, 6.0, -5.0],
        [0.0, 1.0, 10.0, 1.0],
        [10.0, -1.0, 10.0, 1.0],
    ]
)
T_CORNERS = np.array([[4.0, -1.0], [6.0, -1.0], [10.0, 1.0], [10.0, -1.0]])


def _wall_pts(p0, p1, step):
    n = round(math.dist(p0, p1) / step) + 1
    return _line_points(p0, p1, n, 0.0, np.random.default_rng(0))


def test_a_corner_counts_as_passed_only_when_the_laser_traces_both_its_walls():
    drive_by = [
        _wall_pts((0.0, -1.0), (4.0, -1.0), 0.04),
        _wall_pts((6.0, -1.0), (9.5, -1.0), 0.04),
    ]
    left = _wall_pts((0.0, 1.0), (9.5, 1.0), 0.04)
    end = _wall_pts((10.0, -0.3), (10.0, 1.0), 0.1)  # the end wall, swept while turning
    pts = np.vstack([*drive_by, left, end])
    # the spur's side walls run parallel to the scan plane and are never traced: the
    # junction's corners are not passed; both of the end wall's are (its traced piece
    # starts 0.7 m from (10, -1), within TRACE_GATE_M)
    assert traced_corners(T_CORNERS, T_WALLS, pts).tolist() == [False, False, True, True]
    # 1.5 m of the spur's wall seen at the junction makes that corner passed
    spur = _wall_pts((4.0, -1.1), (4.0, -2.6), 0.1)
    seen = traced_corners(T_CORNERS, T_WALLS, np.vstack([pts, spur]))
    assert seen.tolist() == [True, False, True, True]
    # a cabinet (0.9 m) against the left wall next to the corner hides the wall there (0.2 m
    # left of it); a pillar (0.4 m) does not
    cabinet = left[(left[:, 0] < 8.4) | (left[:, 0] > 9.3)]
    assert not traced_corners(T_CORNERS, T_WALLS, np.vstack([*drive_by, cabinet, end]))[2]
    pillar = left[(left[:, 0] < 8.8) | (left[:, 0] > 9.2)]
    assert traced_corners(T_CORNERS, T_WALLS, np.vstack([*drive_by, pillar, end]))[2]
    # an end wall with fewer than TRACE_MIN_POINTS points is not traced
    few = traced_corners(T_CORNERS, T_WALLS, np.vstack([*drive_by, left, end[:5]]))
    assert few.tolist() == [False, False, False, False]


def test_true_wall_base_is_the_band_median_within_the_window():
    # two scans, four beams: two left, two right; elevations 0, 5, 30 (out of band), -5 deg
    elev = np.radians([0.0, 5.0, 30.0, -5.0])
    sides = np.array([LEFT, LEFT, RIGHT, RIGHT])
    hits = np.array(
        [
            [[0.0, 1.0, 0.4], [0.0, 1.2, 0.5], [0.0, -1.0, 1.0], [0.0, -1.0, 0.3]],
            [[1.0, 5.0, 0.4], [1.0, 5.0, 0.5], [1.0, -1.0, 1.0], [1.0, -1.0, 0.01]],
        ]
    )
    ranges = np.array([[1.0, 1.2, 1.5, 1.0], [5.0, 5.0, 1.5, 1.0]])
    pts = true_wall_base(hits, ranges, elev, sides, (-10.0, 10.0), 4.0, 0.05)
    # scan 0: left median of (0, 1) and (0, 1.2), right (0, -1); scan 1: left beyond the
    # 4 m window, right on the floor: nothing
    assert pts.ravel().tolist() == pytest.approx([0.0, 1.1, 0.0, -1.0])


def test_a_detected_corner_at_a_corner_not_scored_is_not_false():
    seq = sequences_from(drive((0.0, 0.0, 0.0), L_ROUTE), L_WALLS)
    lm = detect(seq, LandmarkParams())
    ev = evaluate_landmarks(lm, L_TRUE_WALLS, L_TRUE_CORNERS[:1])
    assert ev["false_corners"] == 1 and ev["missed_corners"] == 0
    ev = evaluate_landmarks(
        lm, L_TRUE_WALLS, L_TRUE_CORNERS[:1], unscored_corners=L_TRUE_CORNERS[1:]
    )
    assert ev["false_corners"] == 0 and ev["missed_corners"] == 0


def test_a_wall_grows_past_a_pillar_in_front_of_it_to_the_corner(monkeypatch):
    # a pillar 0.4 m wide, 0.2 m proud of the right wall just before the outer corner: the
    # drive past it ends the wall's line there, only the turn sweeps the 0.8 m beyond it
    pillar = np.array([[9.8, -1.0, 9.8, -0.8], [9.8, -0.8, 10.2, -0.8], [10.2, -0.8, 10.2, -1.0]])
    seq = sequences_from(drive((0.0, 0.0, 0.0), L_ROUTE), np.vstack([L_WALLS, pillar]))
    ev = evaluate_landmarks(detect(seq, LandmarkParams()), L_TRUE_WALLS, L_TRUE_CORNERS)
    assert ev["missed_corners"] == 0 and ev["false_corners"] == 0
    assert ev["corner_error_max_m"] < 0.02
    monkeypatch.setattr(detection, "GROW_HIDDEN_MAX", 0)  # the pillar's points end the walk
    ev = evaluate_landmarks(detect(seq, LandmarkParams()), L_TRUE_WALLS, L_TRUE_CORNERS)
    assert ev["missed_corners"] == 1


def test_a_wall_only_a_turn_swept_is_extracted_with_the_sweep_gate():
    # the end wall seen only while turning: 20 footprints 0.16 m apart at 1.2 m range, just
    # over k_pp * r (0.12 m) and within k_pp_sweep * r (0.24 m)
    seq = WallBaseSequences()
    seq.append_points(LEFT, _rows((0.0, 1.0), (5.0, 1.0), 200))
    seq.append_points(RIGHT, _rows((5.0, 0.9), (5.0, -2.1), 20, 200, 1.2))
    assert detect(seq, LandmarkParams(k_pp_sweep=0.1)).corners == []
    (corner,) = detect(seq, LandmarkParams()).corners
    assert corner.xy == pytest.approx([5.0, 1.0], abs=0.01)


def _outer_wall_behind(gap: np.ndarray) -> np.ndarray:
    """L_WALLS with the outer wall (x = 11) cut open for y in (-0.3, 1.0) and ``gap``'s
    segments placed there: the left turn at x = 10 sweeps 8 footprints of the outer wall
    between its corner (11, -1) and the gap, too few for a wall of their own."""
    cut = [[11.0, -1.0, 11.0, -0.3], [11.0, 1.0, 11.0, 9.0]]
    return np.vstack([np.delete(L_WALLS, 7, axis=0), cut, gap.reshape(-1, 4)])


def test_a_wall_grows_across_a_cabinet_or_a_window_to_its_corner():
    cabinet = np.array([[11.0, -0.3, 10.5, -0.3], [10.5, -0.3, 10.5, 1.0], [10.5, 1.0, 11.0, 1.0]])
    for gap in (cabinet, np.empty((0, 4))):  # the window returns nothing
        seq = sequences_from(drive((0.0, 0.0, 0.0), L_ROUTE), _outer_wall_behind(gap))
        for grow_m, missed in ((0.0, 1), (4.0, 0)):
            params = LandmarkParams(grow_occluded_m=grow_m)
            ev = evaluate_landmarks(detect(seq, params), L_TRUE_WALLS, L_TRUE_CORNERS)
            assert ev["missed_corners"] == missed and ev["false_corners"] == 0
        assert ev["corner_error_max_m"] < 0.02


def test_a_wall_does_not_grow_across_an_opening():
    # a room 2 m deep behind the gap: its back wall (x = 13) is seen through the opening
    room = np.array([[11.0, -0.3, 13.0, -0.3], [13.0, -0.3, 13.0, 1.0], [13.0, 1.0, 11.0, 1.0]])
    seq = sequences_from(drive((0.0, 0.0, 0.0), L_ROUTE), _outer_wall_behind(room))
    lm = detect(seq, LandmarkParams(grow_occluded_m=4.0))
    outer = [w.line for w in lm.walls if abs(w.line.start[0] - 11.0) < 0.05]
    assert outer and all(min(f.start[1], f.end[1]) > 0.9 for f in outer)
    ev = evaluate_landmarks(lm, L_TRUE_WALLS, L_TRUE_CORNERS)
    assert ev["missed_corners"] == 1 and ev["false_corners"] == 0


def test_a_wall_seen_in_short_pieces_between_cabinets_is_one_wall():
    # a wall (y = -1, range 1.0 m) seen 0.5 m at a time between cabinets 0.9 m wide and
    # 0.4 m proud of it (range 0.6 m): no piece is long enough for a wall of its own
    rows, x = [], 0.0
    for k in range(6):
        rows.append(_rows((x, -1.0), (x + 0.5, -1.0), 13, 38 * k, 1.0))
        rows.append(_rows((x + 0.55, -0.6), (x + 1.45, -0.6), 25, 38 * k + 13, 0.6))
        x += 1.5
    rows.append(_rows((x, -1.0), (x + 0.5, -1.0), 13, 38 * 6, 1.0))
    seq = WallBaseSequences()
    seq.append_points(RIGHT, np.vstack(rows))
    assert detect(seq, LandmarkParams(grow_occluded_m=0.0)).walls == []
    # the pieces grow across the cabinets into one wall; the cabinets' fronts, collinear
    # too, do not grow across the wall seen behind them
    (wall,) = detect(seq, LandmarkParams()).walls
    assert wall.line.n_points == 7 * 13
    assert wall.line.rho == pytest.approx(1.0, abs=0.01)
    assert wall.line.length_m == pytest.approx(9.5, abs=0.05)
