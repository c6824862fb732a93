"""The Nav2 occupancy grid (map.pgm + map.yaml parsed back by hand and with PyYAML, read
the way map_server reads them) and the floor plan (SVG through an XML parser, DXF through
ezdxf's own reader)."""

from __future__ import annotations

import io
import math
import time
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

import ezdxf
import numpy as np
import pytest
import requests
import yaml

from server.app.api.app import create_app
from server.app.cli.main import main as cli
from server.app.session import Session
from server.app.sources.replay import ReplaySource
from server.core.landmarks.detection import Corner, Landmarks, Wall
from server.core.landmarks.line_fit import LineFit
from server.core.mapping.trajectory import TrajectoryLog
from server.core.pipeline import Pipeline
from server.io.export import MapSnapshot
from server.io.floorplan import PX_PER_M, svg_text, write_dxf
from server.io.occupancy_grid import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    map_yaml,
    occupancy_grid,
    pgm_bytes,
    write_grid_files,
)
from server.io.recording import McapRecorder
from server.sim.harness import serve
from server.sim.synthetic import corridor_stream
from tests.interop_data import record_simulation

HALF_WIDTH = 1.2  # corridor_stream's walls at y = +-1.2 m, laser at 0.40 m, 0.2 m/s along +x
SVG = "{http://www.w3.org/2000/svg}"


def read_map_server(pgm: bytes, yml: str) -> tuple[dict, np.ndarray]:
    """(the YAML, a trinary image: 1 occupied, 0 free, -1 unknown; row 0 = lowest y), read
    as map_server reads them: p = (255 - v) / 255 (negate 0), thresholds from the YAML."""
    meta = yaml.safe_load(yml)
    magic, w, h, maxval, body = pgm.split(maxsplit=4)
    assert magic == b"P5" and int(maxval) == 255
    pixels = np.frombuffer(body, dtype=np.uint8).reshape(int(h), int(w))
    p = (255.0 - pixels) / 255.0
    out = np.where(p > meta["occupied_thresh"], 1, np.where(p < meta["free_thresh"], 0, -1)).astype(
        int
    )
    return meta, out[::-1]


def cell(meta: dict, img: np.ndarray, x: float, y: float) -> int:
    res, (ox, oy, _) = meta["resolution"], meta["origin"]
    return int(img[math.floor((y - oy) / res), math.floor((x - ox) / res)])


@pytest.fixture(scope="module")
def corridor():
    p = Pipeline()
    for ev in corridor_stream(10.0):
        p.step(ev)
    p.flush()
    return p


def test_grid_of_the_corridor_walls_occupied_inside_free_outside_unknown(corridor, tmp_path):
    grid = MapSnapshot.of(corridor, with_landmarks=False).grid(0.1, 0.5, 0.05)
    pgm, yml = write_grid_files(grid, tmp_path)
    meta, img = read_map_server(pgm.read_bytes(), yml.read_text())
    assert meta["image"] == "map.pgm" and meta["mode"] == "trinary" and meta["negate"] == 0
    assert meta["resolution"] == 0.05 and len(meta["origin"]) == 3
    for x in (0.3, 1.0, 1.7):
        for y in (-0.9, -0.3, 0.0, 0.5, 1.0):
            assert cell(meta, img, x, y) == 0, (x, y)  # free: rays crossed the band here
        for side in (-1, 1):  # the wall: the cell at |y| = 1.2 (or its neighbour) occupied
            near = [cell(meta, img, x, side * (HALF_WIDTH + d)) for d in (-0.02, 0.02)]
            assert 1 in near, (x, side, near)
    res, oy = meta["resolution"], meta["origin"][1]
    ys = oy + (np.arange(img.shape[0]) + 0.5) * res
    assert (img[np.abs(ys) > HALF_WIDTH + 0.06] != 0).all()  # nothing free behind the walls
    assert (img == 1).sum() > 50


def test_grid_cells_no_ray_crossed_are_unknown_and_hits_win_over_rays():
    """Two single beams, seen from two poses far apart: each ray's cells are free, its end
    occupied, and the cells between the two rays unknown."""
    traj = TrajectoryLog()
    traj.append(0.0, 0.0, 0.0, 0.0)
    traj.append(1.0, 0.0, 0.0, 0.0)
    traj.append(2.0, 5.0, 4.0, 0.0)
    traj.append(3.0, 5.0, 4.0, 0.0)
    xyz = np.array([[0.0, 1.0, 0.3], [5.0, 5.0, 0.3], [5.0, 3.0, 0.0]], dtype=np.float32)
    t = np.array([0.5, 2.5, 2.5])
    grid = occupancy_grid(lambda: iter([(xyz, t)]), traj, np.array([0.0, 0.0, 0.3]), 0.1, 0.5, 0.1)
    assert grid.cells[grid.cell_of(0.0, 1.0)] == OCCUPIED
    assert grid.cells[grid.cell_of(0.0, 0.5)] == FREE
    assert grid.cells[grid.cell_of(5.0, 5.0)] == OCCUPIED
    assert grid.cells[grid.cell_of(5.0, 4.5)] == FREE
    # the third beam goes down to the floor (z = 0, outside the band): free only while its
    # ray is above z = 0.1, i.e. the first two thirds of the way from (5, 4) to (5, 3)
    assert grid.cells[grid.cell_of(5.0, 3.5)] == FREE
    assert grid.cells[grid.cell_of(5.0, 3.05)] == UNKNOWN
    assert grid.cells[grid.cell_of(2.5, 2.5)] == UNKNOWN
    assert (grid.origin_x, grid.origin_y) == pytest.approx((0.0, 0.0))
    # map_server reads every cell back as it is: unknown stays unknown, not free
    _, img = read_map_server(pgm_bytes(grid), map_yaml(grid))
    trinary = {OCCUPIED: 1, FREE: 0, UNKNOWN: -1}
    assert np.array_equal(img, np.vectorize(trinary.get)(grid.cells))
    assert {FREE, OCCUPIED, UNKNOWN} == set(np.unique(grid.cells))


def test_grid_band_and_resolution_are_options(corridor, tmp_path):
    snap = MapSnapshot.of(corridor, with_landmarks=False)
    fine, coarse = snap.grid(0.1, 0.5, 0.05), snap.grid(0.1, 0.5, 0.2)
    assert fine.cells.shape[1] > 3 * coarse.cells.shape[1]
    # a band above the laser's height (0.4 m): the walls' points there are occupied too,
    # and free space comes from rays rising through it
    high = snap.grid(1.0, 2.0, 0.1)
    assert (high.cells == 100).any() and (high.cells == 0).any()
    # the floor only (z ~ 0) is not in a 0.1-0.5 band: no occupied cell in mid-corridor
    i, j = fine.cell_of(1.0, 0.0)
    assert fine.cells[i, j] == 0
    with pytest.raises(ValueError, match="z_min < z_max"):
        snap.grid(0.5, 0.1, 0.05)
    with pytest.raises(ValueError, match="resolution"):
        snap.grid(0.1, 0.5, 0.0)


def test_export_grid_cli_and_rest_zip(tmp_path):
    rec = tmp_path / "c.mcap"
    p = Pipeline()
    with McapRecorder(rec, p.params, fsync=False) as r:
        for ev in corridor_stream(6.0):
            p.step(ev)
            r(ev)
    out = tmp_path / "grid"
    band = ["--band", "0.1", "0.5", "--resolution", "0.1"]
    assert cli(["export", str(rec), "--format", "grid", "--out", str(out), *band]) == 0
    meta, img = read_map_server((out / "map.pgm").read_bytes(), (out / "map.yaml").read_text())
    assert meta["resolution"] == 0.1 and cell(meta, img, 0.5, 0.0) == 0
    assert "z from 0.1 to 0.5 m" in (out / "map.yaml").read_text()
    assert (img == 1).any()
    # a band above the ceiling (3 m): no map point and no ray in it, nothing occupied
    high = tmp_path / "high"
    assert (
        cli(["export", str(rec), "--format", "grid", "--out", str(high), "--band", "3.5", "4"]) == 0
    )
    _, img = read_map_server((high / "map.pgm").read_bytes(), (high / "map.yaml").read_text())
    assert not (img == 1).any() and not (img == 0).any()
    assert cli(["export", str(rec), "--format", "grid", "--out", str(out), "--voxel", "0.1"]) == 2
    bad = ["export", str(rec), "--format", "grid", "--out", str(tmp_path / "g2")]
    assert cli([*bad, "--band", "0.5", "0.1"]) == 2 and not (tmp_path / "g2").exists()

    session = Session(ReplaySource(lambda: corridor_stream(3.0), speed=None)).start()
    try:
        deadline = time.monotonic() + 10
        while session.status()["counts"]["scans"] < 29 and time.monotonic() < deadline:
            time.sleep(0.05)
        with serve(create_app(session)) as url:
            r = requests.get(
                f"{url}/api/map", params={"format": "grid", "resolution": 0.1}, timeout=30
            )
            assert r.status_code == 200, r.text
            assert r.headers["content-type"] == "application/zip"
            z = zipfile.ZipFile(io.BytesIO(r.content))
            assert sorted(z.namelist()) == ["map.pgm", "map.yaml"]
            meta, img = read_map_server(z.read("map.pgm"), z.read("map.yaml").decode())
            assert meta["resolution"] == 0.1 and cell(meta, img, 0.2, 0.0) == 0
            assert (img == 1).any()
            bad = requests.get(
                f"{url}/api/map", params={"format": "grid", "z_min": 1, "z_max": 0}, timeout=10
            )
            assert bad.status_code == 422 and "z_min < z_max" in bad.json()["error"]
    finally:
        session.close()


def _wall(x0, y0, x1, y1) -> Wall:
    d = np.array([x1 - x0, y1 - y0])
    n = np.array([-d[1], d[0]]) / np.hypot(*d)
    rho = float(n @ (x0, y0))
    alpha = math.atan2(n[1], n[0])
    fit = LineFit(rho, alpha, np.eye(2) * 1e-6, np.array([x0, y0]), np.array([x1, y1]), 50, 0.01)
    return Wall(fit, ("left",))


@pytest.fixture
def plan():
    walls = [_wall(0.0, 1.2, 8.0, 1.2), _wall(0.0, -1.2, 8.0, -1.2), _wall(8.0, -1.2, 8.0, 1.2)]
    corners = [
        Corner(np.array([8.0, 1.2]), np.eye(2) * 1e-4, (0, 2), 90.0),
        Corner(np.array([8.0, -1.2]), np.eye(2) * 1e-4, (1, 2), 90.0),
    ]
    traj = np.column_stack(
        [np.linspace(0, 40, 200), np.linspace(0, 7, 200), np.zeros(200), np.zeros(200)]
    )
    return Landmarks(walls, corners, None), traj


def test_svg_parses_and_draws_walls_corners_grid_and_scale_in_metres(plan):
    landmarks, traj = plan
    root = ET.fromstring(svg_text(landmarks, traj).encode())
    assert root.tag == f"{SVG}svg"
    s = float(root.get("data-px-per-m"))
    x0, y1 = float(root.get("data-x0-m")), float(root.get("data-y1-m"))
    assert s == PX_PER_M

    def world(u, v):
        return float(u) / s + x0, y1 - float(v) / s

    groups = {g.get("id"): g for g in root.iter(f"{SVG}g")}
    assert set(groups) >= {"grid", "trajectory", "walls", "corners", "scale-bar"}
    walls = groups["walls"].findall(f"{SVG}line")
    assert len(walls) == 3
    for line, wall in zip(walls, landmarks.walls, strict=True):
        a = world(line.get("x1"), line.get("y1"))
        b = world(line.get("x2"), line.get("y2"))
        assert np.allclose([a, b], [wall.line.start, wall.line.end], atol=1e-3)
    circles = groups["corners"].findall(f"{SVG}circle")
    labels = [t.text for t in groups["corners"].findall(f"{SVG}text")]
    assert labels == ["C0", "C1"]
    for c, corner in zip(circles, landmarks.corners, strict=True):
        assert np.allclose(world(c.get("cx"), c.get("cy")), corner.xy, atol=1e-3)
    # one grid line on every whole metre of the drawing, 1 m apart
    xs = sorted(float(ln.get("x1")) for ln in groups["grid"] if ln.get("x1") == ln.get("x2"))
    assert np.allclose(np.diff(xs), s) and all(world(u, 0)[0] % 1 == 0 for u in xs)
    bar = groups["scale-bar"]
    length = float(bar.get("data-length-m"))
    (bl,) = bar.findall(f"{SVG}line")
    assert float(bl.get("x2")) - float(bl.get("x1")) == pytest.approx(length * s)
    assert bar.find(f"{SVG}text").text == f"{length:g} m"
    pts = groups["trajectory"].find(f"{SVG}polyline").get("points").split()
    assert len(pts) == 200 and np.allclose(world(*pts[-1].split(",")), (7.0, 0.0), atol=1e-3)


def test_dxf_reads_back_with_ezdxf_layers_and_metres(plan, tmp_path):
    landmarks, traj = plan
    path = tmp_path / "plan.dxf"
    with open(path, "wb") as f:
        write_dxf(landmarks, traj, f)
    doc = ezdxf.readfile(path)
    assert doc.header["$INSUNITS"] == 6  # metres
    assert {"WALLS", "CORNERS", "TRAJECTORY"} <= {layer.dxf.name for layer in doc.layers}
    msp = doc.modelspace()
    lines = msp.query('LINE[layer=="WALLS"]')
    assert len(lines) == 3
    for line, wall in zip(lines, landmarks.walls, strict=True):
        assert np.allclose(
            [line.dxf.start.vec2, line.dxf.end.vec2], [wall.line.start, wall.line.end]
        )
    points = msp.query('POINT[layer=="CORNERS"]')
    assert [tuple(p.dxf.location.vec2) for p in points] == [(8.0, 1.2), (8.0, -1.2)]
    assert len(msp.query('CIRCLE[layer=="CORNERS"]')) == 2
    assert [t.dxf.text for t in msp.query('TEXT[layer=="CORNERS"]')] == ["C0", "C1"]
    (poly,) = msp.query('LWPOLYLINE[layer=="TRAJECTORY"]')
    assert len(poly) == 200 and tuple(poly[-1][:2]) == (7.0, 0.0)


def test_export_svg_and_dxf_from_a_recording(tmp_path):
    rec = record_simulation(tmp_path / "run.mcap", duration_s=10.0)
    for fmt in ("svg", "dxf"):
        out = tmp_path / f"plan.{fmt}"
        assert cli(["export", str(rec), "--format", fmt, "--out", str(out)]) == 0
    root = ET.parse(tmp_path / "plan.svg").getroot()
    n_svg = len(next(g for g in root.iter(f"{SVG}g") if g.get("id") == "walls"))
    doc = ezdxf.readfile(Path(tmp_path / "plan.dxf"))
    assert n_svg == len(doc.modelspace().query('LINE[layer=="WALLS"]')) >= 2
    assert len(doc.modelspace().query('LWPOLYLINE[layer=="TRAJECTORY"]')) == 1
