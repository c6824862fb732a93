"""The viewer's scene parts without a browser: robot mesh, map nodes, parameter binding."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import viser

from drivers.omnidrive import PRESETS, WHEEL_ANGLES
from server.core.mapping.mapstore import MapStore
from server.core.mapping.trajectory import PoseStdLog
from server.core.params import LandmarkParams, LaserMount, Params, SlamParams
from server.sim.synthetic import append_points
from web.colouring import (
    COLOR_MODES,
    RAMP,
    MapStyle,
    Section,
    ramp_colors,
    time_span,
    wall_distance,
)
from web.controls import (
    LM,
    PARAM_SLIDERS,
    SLAM,
    param_change,
    param_value,
    retune_text,
    status_text,
)
from web.landmark_layer import ellipse_segments, wall_planes
from web.robot_mesh import CHASSIS_DIAMETER_M, CHASSIS_HEIGHT_M, robot_parts, yaw_wxyz
from web.scene import MapLayer, trajectory_segments
from web.voxel_layer import VoxelLayer


def signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    """Volume enclosed by a closed mesh; > 0 when its faces wind outward."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def test_robot_mesh_has_the_robotinos_dimensions() -> None:
    layout = PRESETS["robotino2"]
    parts = {p.name: p for p in robot_parts(layout, LaserMount())}
    assert set(parts) == {"chassis", "wheels", "bridge", "laser"}
    for p in parts.values():
        assert p.vertices.dtype == np.float32 and p.faces.dtype == np.uint32
        assert p.faces.max() < len(p.vertices)
        assert signed_volume(p.vertices, p.faces) > 0.0
    chassis = parts["chassis"].vertices
    assert np.ptp(chassis[:, 0]) == pytest.approx(CHASSIS_DIAMETER_M, abs=1e-3)
    assert chassis[:, 2].max() == pytest.approx(CHASSIS_HEIGHT_M, abs=1e-6)
    wheels = parts["wheels"].vertices.reshape(3, -1, 3)
    assert wheels[:, :, 2].min() == pytest.approx(0.0, abs=1e-6)  # on the floor
    for wheel, a in zip(wheels, WHEEL_ANGLES, strict=True):
        centre = wheel.mean(axis=0)
        assert math.hypot(centre[0], centre[1]) == pytest.approx(layout.rb, abs=1e-3)
        assert math.atan2(centre[1], centre[0]) % (2 * math.pi) == pytest.approx(a, abs=1e-3)
        assert np.ptp(wheel[:, 2]) == pytest.approx(2 * layout.rw, abs=1e-3)
    laser = parts["laser"]
    assert laser.color == (40, 200, 60)
    assert laser.vertices.mean(axis=0) == pytest.approx((0.0, 0.0, 0.40), abs=1e-6)
    high = robot_parts(layout, LaserMount(z=0.8))
    assert high[3].vertices[:, 2].mean() == pytest.approx(0.8, abs=1e-6)
    assert high[2].vertices[:, 2].max() < 0.8  # the bridge stays under the laser


def test_yaw_quaternion() -> None:
    w, x, y, z = yaw_wxyz(math.pi / 2)
    assert (w, x, y, z) == pytest.approx((math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)))


def test_height_colors_span_blue_to_red() -> None:
    c = ramp_colors(np.array([-1.0, 0.0, 1.4, 2.8, 9.0]), 0.0, 2.8)
    assert c.dtype == np.uint8 and c.shape == (5, 3)
    assert tuple(c[0]) == tuple(c[1]) == (48, 18, 160)
    assert tuple(c[3]) == tuple(c[4]) == (220, 40, 30)
    assert tuple(c[2]) == (50, 200, 80)


def test_map_layer_resends_only_the_node_being_filled() -> None:
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        layer = MapLayer(server.scene, node_points=1_000)
        store = MapStore(chunk_size=2_500)  # 3 nodes of 834 points per chunk
        assert layer.layout(2_500) == (3, 834)

        def add(n: int, t0: float = 0.0) -> None:
            xyz = np.random.default_rng(n).normal(size=(n, 3)).astype(np.float32)
            append_points(store, xyz, t0=t0, dt=0.001)

        add(2_000)
        first, drop = layer.snapshot(store)
        assert [(u.node, len(u.xyz)) for u in first] == [(0, 834), (1, 834), (2, 332)]
        assert drop == []
        layer.apply(first)
        assert layer.names == ["/map/chunk_0000", "/map/chunk_0001", "/map/chunk_0002"]
        assert layer.snapshot(store) == ([], [])
        add(1_000, t0=10.0)  # completes chunk 0 (node 2), starts chunk 1 (node 3)
        second, _ = layer.snapshot(store)
        assert [(u.node, len(u.xyz)) for u in second] == [(2, 832), (3, 500)]  # 834+834+832
        np.testing.assert_array_equal(second[1].xyz, store.chunks[1].project().xyz)
        layer.apply(second)
        assert layer.snapshot(store) == ([], [])
        # a window from t = 5 s keeps only the nodes holding newer points
        changed, drop = layer.snapshot(store, keep_from_t=5.0)
        assert changed == [] and drop == [0, 1]
        layer.apply(changed, drop)
        assert layer.names == ["/map/chunk_0002", "/map/chunk_0003"]
        assert len(layer.shown()) == 832 + 500
        # a new map (a restarted replay) drops every node
        _, drop = layer.snapshot(MapStore(chunk_size=2_500))
        assert sorted(drop) == [2, 3]
    finally:
        server.stop()


def test_trajectory_segments_join_consecutive_poses() -> None:
    poses = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0]])
    seg = trajectory_segments(poses, z=0.5)
    assert seg.shape == (2, 2, 3) and seg.dtype == np.float32
    assert seg[1].tolist() == [[1.0, 0.0, 0.5], [1.0, 2.0, 0.5]]
    long = trajectory_segments(np.column_stack([np.arange(10_001.0), np.zeros(10_001)]))
    assert len(long) <= 4000 and long[-1, 1, 0] == 10_000.0


def test_sliders_bind_to_the_parameter_model() -> None:
    params = Params()
    for spec in PARAM_SLIDERS:
        value = param_value(params, spec.path)
        assert spec.min <= value <= spec.max, spec.label
        updated = params.updated(param_change(params, spec.path, spec.max))
        assert param_value(updated, spec.path) == spec.max
    change = param_change(params, ("ekf", "q_wheel", 1), 0.3)
    assert change == {"ekf": {"q_wheel": [0.02, 0.3, 0.02]}}


def test_status_text_names_state_pose_and_ir() -> None:
    text = status_text(
        {
            "state": "running",
            "mode": "manual",
            "navigator": "manual",
            "pose": {"x": 1.5, "y": -0.25, "theta": math.pi / 2},
            "counts": {"scans": 3, "points": 1539},
            "ir_m": [0.3] * 9,
            "rates_hz": {"OdometryReading": 10.0},
            "devices": {"replay": {"ok": True, "detail": "playing"}},
        }
    )
    assert "running (manual)" in text and "x 1.500 m" in text and "θ 90.0°" in text
    assert text.count("0.30") == 9 and "Odometry 10.0" in text and "1,539 points" in text


def test_status_text_shows_the_smoother_and_the_updates_it_refused() -> None:
    doc = {
        "state": "running",
        "pose": {"x": 0.0, "y": 0.0, "theta": 0.0},
        "counts": {"scans": 3, "points": 1539},
        "smoother": {
            "keyframes": 120,
            "updates": 121,
            "loop_closures": 2,
            "edges": 16,
            "edges_seen_again": 12,
            "failed_updates": 0,
            "dropped_factors": 0,
            "last_failure": None,
            "factorization": "CHOLESKY",
        },
    }
    lines = status_text(doc).split("  \n")
    assert "**Smoother:** 120 keyframes · 2 loop closures · 16 edges (12 seen again)" in lines
    doc["smoother"] |= {"failed_updates": 1, "dropped_factors": 27, "last_failure": "Indet"}
    assert (
        "**Smoother:** 120 keyframes · 2 loop closures · 16 edges (12 seen again) · 1 updates "
        "refused (27 factors dropped): Indet"
    ) in status_text(doc).split("  \n")
    doc["smoother"]["factorization"] = "QR"
    assert (
        "**Smoother:** 120 keyframes · 2 loop closures · 16 edges (12 seen again) · 1 updates "
        "refused (27 factors dropped): Indet · QR factorization (Cholesky refused a rebuild)"
    ) in status_text(doc).split("  \n")
    assert not any(
        line.startswith("**Smoother")
        for line in status_text({**doc, "smoother": None}).split("  \n")
    )


def test_status_text_shows_the_retune() -> None:
    retune = {"state": "idle", "progress": 0.0, "events": 0, "seconds": 0.0, "error": None}
    assert retune_text(retune) == "" and retune_text(None) == ""
    running = {**retune, "state": "running", "progress": 0.425, "events": 12345, "seconds": 3.21}
    assert retune_text(running) == "**Re-tune:** running 42 % (12,345 events in 3.2 s)"
    done = {**running, "state": "done", "progress": 1.0}
    assert retune_text(done).startswith("**Re-tune:** done, map and trajectory swapped in")
    assert retune_text({**retune, "state": "failed", "error": "ValueError: x"}).endswith(
        "failed: ValueError: x"
    )
    assert retune_text({**retune, "state": "cancelled"}) == "**Re-tune:** cancelled"
    doc = {
        "state": "running",
        "pose": {"x": 0.0, "y": 0.0, "theta": 0.0},
        "counts": {"scans": 3, "points": 1539},
        "retune": running,
    }
    assert retune_text(running) in status_text(doc).split("  \n")


def test_voxel_layer_grows_with_surface_not_time() -> None:
    """Two passes over the same points add no voxel; a voxel keeps its first point."""
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        layer = VoxelLayer(server.scene, voxel_m=0.1, tile_m=1.0)
        store = MapStore(chunk_size=1_000)
        rng = np.random.default_rng(1)
        xyz = rng.uniform(0.0, 2.0, size=(3_000, 3)).astype(np.float32)
        append_points(store, xyz, dt=1.0)
        xyz = store.points()  # as kept: to the millimetre
        layer.ingest(layer.take(store))
        expected = len(np.unique(np.floor(xyz / 0.1).astype(int), axis=0))
        assert layer.voxel_count == expected
        assert len(layer.tiles) == 4  # 2 m x 2 m of 1 m tiles
        assert layer.send() == expected and layer.send() == 0  # nothing left to re-send
        again = xyz + rng.uniform(-0.001, 0.001, size=xyz.shape).astype(np.float32)
        append_points(store, again, scan=1, dt=1.0)
        taken = layer.take(store)
        # taken but not yet in the tiles: still the backlog another thread reads
        assert taken is not None and layer.backlog == len(taken.xyz) == len(again)
        layer.ingest(taken)
        assert layer.backlog == 0
        assert abs(layer.voxel_count - expected) < 0.02 * expected  # points on voxel faces
        shown = layer.shown()
        first = {tuple(p) for p in xyz}
        kept = sum(tuple(p) in first for p in shown)
        assert kept >= 0.98 * len(shown)  # the first point of each voxel is what is shown
        layer.set_section(Section(z_min=0.5, z_max=1.0))
        assert layer.send() == len(layer.shown()) < len(shown)
        assert (layer.shown()[:, 2] >= 0.5).all() and (layer.shown()[:, 2] <= 1.0).all()
        both = np.concatenate([xyz, again])
        layer.set_voxel_size(0.5)  # rebuilt from the whole map
        assert layer.voxel_count == 0 and layer.backlog == len(both)
        layer.ingest(layer.take(store))
        assert layer.voxel_count == len(np.unique(np.floor(both / 0.5).astype(int), axis=0))
    finally:
        server.stop()


def test_colour_modes_and_wall_distance() -> None:
    walls = np.array([[[0.0, 0.0, 0.0], [4.0, 0.0, 0.0]], [[0.0, 0.0, 0.0], [0.0, 3.0, 0.0]]])
    xy = np.array([[2.0, 0.3], [-1.0, -1.0], [5.0, 0.0], [0.1, 1.0]])
    np.testing.assert_allclose(wall_distance(xy, walls), [0.3, math.sqrt(2), 1.0, 0.1])
    assert np.isinf(wall_distance(xy, walls[:0])).all()
    xyz = np.column_stack([xy, [0.0, 2.8, 1.4, 0.0]])
    t, rng = np.array([0.0, 30.0, 60.0, 90.0]), np.array([0.0, 4.0, 2.0, 8.0])
    for mode in COLOR_MODES:
        c = MapStyle(color_mode=mode).colors(xyz, t, rng, walls)
        assert c.shape == (4, 3) and c.dtype == np.uint8
    blue, red = tuple(RAMP[0]), tuple(RAMP[-1])
    height = MapStyle().colors(xyz, t, rng, walls)
    assert tuple(height[0]) == blue and tuple(height[1]) == red
    timed = MapStyle(color_mode="time", time_span_s=60.0).colors(xyz, t, rng, walls)
    assert tuple(timed[0]) == blue and tuple(timed[2]) == tuple(timed[3]) == red
    dist = MapStyle(color_mode="wall distance").colors(xyz, t, rng, walls)
    assert tuple(dist[1]) == red and tuple(dist[3]) != red
    assert time_span(10.0) == 60.0 and time_span(61.0) == 120.0 and time_span(3600) == 3840
    assert MapStyle(color_mode="range").legend() == ("laser range", "0 m", "4.0 m")


def test_a_colour_key_changes_exactly_when_the_modes_colours_can() -> None:
    """Changing a scale re-colours the map only in the mode that uses it: a longer time
    span while colouring by height re-sends nothing, but every change that moves a colour
    changes the key."""
    walls = np.array([[[0.0, 0.0, 0.0], [4.0, 0.0, 0.0]]])
    xyz = np.array([[0.5, 0.2, 0.3], [2.0, 0.4, 1.7], [3.0, 1.0, 2.6]])
    t, rng = np.array([0.0, 40.0, 100.0]), np.array([0.5, 2.0, 3.5])
    std = PoseStdLog()
    for k, tk in enumerate(t):
        std.append(float(tk), 0.0, np.diag([0.05 * (k + 1), 0.01, 0.0]))
    changes = {
        "single_rgb": (10, 20, 30),
        "z_min": -0.5,
        "z_max": 2.0,
        "t0": 20.0,
        "time_span_s": 480.0,
        "range_max_m": 2.5,
        "wall_max_m": 0.2,
        "along_max_m": 0.1,
    }
    for mode in COLOR_MODES:
        style = MapStyle(color_mode=mode)
        before = style.colors(xyz, t, rng, walls, std)
        for name, value in changes.items():
            other = replace(style, **{name: value})
            moved = not np.array_equal(other.colors(xyz, t, rng, walls, std), before)
            if moved:
                assert other.colour_key() != style.colour_key(), (mode, name)
    height = MapStyle(color_mode="height")
    assert replace(height, time_span_s=480.0).colour_key() == height.colour_key()
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        layer = MapLayer(server.scene, node_points=1_000)
        store = MapStore(chunk_size=2_500)
        append_points(store, np.ones((500, 3), dtype=np.float32), t0=0.0, dt=0.01)
        layer.restyle(height)
        layer.apply(layer.snapshot(store)[0])
        layer.restyle(replace(height, time_span_s=480.0))
        assert layer.snapshot(store) == ([], [])  # nothing to re-send
        layer.restyle(replace(height, z_max=2.0))
        assert len(layer.snapshot(store)[0]) == 1  # re-coloured
    finally:
        server.stop()


def test_landmark_geometry() -> None:
    seg = np.array([[[0.0, 0.0, 0.02], [3.0, 0.0, 0.02]]], dtype=np.float32)
    v, f = wall_planes(seg, 2.5)
    assert v.shape == (4, 3) and f.shape == (2, 3)
    assert v[:, 2].max() == pytest.approx(2.5) and v[:, 0].max() == pytest.approx(3.0)
    cov = np.array([[0.04, 0.0], [0.0, 0.01]])  # sigma 0.2 m along x, 0.1 m along y
    ring = ellipse_segments(np.array([1.0, 2.0]), cov)[:, 0, :2]
    d = (ring - [1.0, 2.0]) @ np.linalg.inv(cov)
    np.testing.assert_allclose(np.einsum("ij,ij->i", d, ring - [1.0, 2.0]), 5.991, rtol=1e-6)
    assert np.abs(ring[:, 0] - 1.0).max() == pytest.approx(0.2 * math.sqrt(5.991), rel=1e-3)


def test_every_detector_parameter_has_a_control_in_the_landmarks_folder() -> None:
    """README promises the Landmarks folder tunes the detector: every ``params.landmarks``
    field but the beam bands (which beams are wall base or ceiling: the laser's geometry)
    has a slider there, the extractor its dropdown."""
    folder = {s.path[1] for s in PARAM_SLIDERS if s.folder == LM}
    bands = {"wall_elevation_min_deg", "wall_elevation_max_deg", "ceiling_elevation_min_deg"}
    assert folder | {"extractor"} | bands == set(LandmarkParams.model_fields)
    assert not folder & (bands | {"extractor"})


def test_every_slam_parameter_has_a_slider_in_the_slam_folder() -> None:
    """README promises the SLAM folder holds every ``params.slam`` field."""
    folder = {s.path[1] for s in PARAM_SLIDERS if s.folder == SLAM}
    assert folder == set(SlamParams.model_fields)
