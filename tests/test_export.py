"""Map exports read back with their own independent readers, voxel down-sampling, and a
5 M point export that streams without a second copy of the map."""

import io
import time
import tracemalloc

import laspy
import numpy as np
import pytest
import requests
from plyfile import PlyData
from pypcd4 import PointCloud

from server.app.api.app import create_app
from server.app.session import Session
from server.app.sources.replay import ReplaySource
from server.core.mapping.mapstore import MapStore
from server.core.mapping.projection import BeamGeometry
from server.core.params import LaserMount
from server.core.pipeline import Pipeline
from server.io.export import (
    LAS_SCALE_M,
    MAP_FORMATS,
    iter_map,
    map_vertices,
    voxel_masks,
    write_map,
)
from server.sim.harness import serve
from server.sim.synthetic import corridor_stream


@pytest.fixture(scope="module")
def store():
    p = Pipeline(chunk_size=6_000)  # several chunks, the last one partly filled
    for ev in corridor_stream(4.0):
        p.step(ev)
    p.flush()
    assert len(p.map.chunks) > 3
    return p.map


def export(store, fmt, voxel=None):
    buf = io.BytesIO()
    write_map(store, fmt, buf, voxel_m=voxel)
    buf.seek(0)
    return buf


def test_ply_reads_back_exactly_with_plyfile(store):
    v = map_vertices(store)
    data = PlyData.read(export(store, "ply"))["vertex"].data
    assert len(data) == len(store)
    for name in ("x", "y", "z", "scan", "t", "range"):
        assert np.array_equal(data[name], v[name]), name
    assert np.array_equal(np.column_stack([data["x"], data["y"], data["z"]]), store.points())


def test_pcd_reads_back_exactly_with_pypcd4(store):
    v = map_vertices(store)
    pc = PointCloud.from_fileobj(export(store, "pcd"))
    assert pc.fields == ("x", "y", "z", "scan", "t", "range") and pc.points == len(store)
    a = pc.pc_data
    for name in pc.fields:
        assert np.array_equal(a[name], v[name]), name


def test_las_reads_back_with_laspy(store):
    v = map_vertices(store)
    las = laspy.read(export(store, "las"))
    assert las.header.point_count == len(store)
    for axis in "xyz":
        assert np.abs(np.asarray(las[axis]) - v[axis]).max() <= LAS_SCALE_M / 2 + 1e-7
    assert np.array_equal(las.gps_time, v["t"])
    assert np.array_equal(las["scan"], v["scan"]) and np.array_equal(las["range"], v["range"])
    pts = store.points()
    assert np.allclose(las.header.mins, pts.min(axis=0), atol=LAS_SCALE_M)
    assert np.allclose(las.header.maxs, pts.max(axis=0), atol=LAS_SCALE_M)


def test_csv_reads_back_with_numpy(store):
    v = map_vertices(store)
    buf = export(store, "csv")
    assert buf.readline() == b"x,y,z,scan,t,range\n"
    a = np.loadtxt(buf, delimiter=",")
    assert a.shape == (len(store), 6)
    for i, name in enumerate(("x", "y", "z", "range")):
        col = a[:, [0, 1, 2, 5][i]]
        assert np.abs(col - v[name]).max() <= 5e-5 + 1e-6, name
    assert np.array_equal(a[:, 3], v["scan"]) and np.abs(a[:, 4] - v["t"]).max() <= 5e-7 + 1e-12


@pytest.mark.parametrize("fmt", MAP_FORMATS)
def test_voxel_down_sampling_keeps_one_point_per_occupied_voxel(store, fmt):
    voxel = 0.1
    v = map_vertices(store)
    keys = {tuple(k) for k in np.floor(store.points() / voxel).astype(int)}
    buf = export(store, fmt, voxel)
    if fmt == "ply":
        out = PlyData.read(buf)["vertex"].data
        xyz = np.column_stack([out["x"], out["y"], out["z"]])
    elif fmt == "pcd":
        out = PointCloud.from_fileobj(buf).pc_data
        xyz = np.column_stack([out["x"], out["y"], out["z"]])
    elif fmt == "las":
        out = laspy.read(buf)
        xyz = np.column_stack([out.x, out.y, out.z])
    else:
        xyz = np.loadtxt(buf, delimiter=",", skiprows=1)[:, :3]
    assert len(xyz) == len(keys) < len(v) / 5
    if fmt in ("ply", "pcd"):  # exact values: the kept points are map points
        kept = {tuple(k) for k in np.floor(xyz / voxel).astype(int)}
        assert kept == keys
        assert np.isin(out["t"], v["t"]).all()
    masks = voxel_masks(store, voxel)
    assert sum(int(m.sum()) for m in masks) == len(keys)


def test_bad_format_and_voxel_are_refused(store):
    with pytest.raises(ValueError, match="unknown map format"):
        write_map(store, "xyz", io.BytesIO())
    with pytest.raises(ValueError, match="voxel size"):
        write_map(store, "ply", io.BytesIO(), voxel_m=0.0)
    with pytest.raises(ValueError, match="too small"):
        write_map(store, "ply", io.BytesIO(), voxel_m=1e-9)


class Sink:
    """A write-only, seekable byte counter (keeps nothing)."""

    def __init__(self):
        self.pos = self.size = 0

    def write(self, b):
        n = memoryview(b).nbytes
        self.pos += n
        self.size = max(self.size, self.pos)
        return n

    def tell(self):
        return self.pos

    def seek(self, off, whence=0):
        self.pos = off if whence == 0 else (self.pos + off if whence == 1 else self.size + off)
        return self.pos

    def seekable(self):
        return True

    def writable(self):
        return True

    def flush(self):
        pass


@pytest.fixture(scope="module")
def big():
    n, k = 5_000_000, 50_000
    store = MapStore(k)
    rng = np.random.default_rng(0)
    geometry = BeamGeometry.of(np.linspace(-2.0, 2.0, k), LaserMount().matrix())
    beams = np.arange(k)
    ranges = rng.uniform(0.1, 4, k)
    for i in range(n // k):
        pose = np.array([[i * 0.01, 0.0, 0.0]] * 2)
        store.append(i, i * 0.1, 1e-6, geometry, beams, ranges, (i * 0.1, i * 0.1 + 0.05), pose)
    assert len(store) == n
    return store


@pytest.mark.parametrize("fmt", ["ply", "pcd", "las"])
def test_five_million_points_stream_without_a_second_copy(big, fmt):
    copy_bytes = len(big) * map_vertices(MapStore()).dtype.itemsize  # 30 B per point
    sink = Sink()
    tracemalloc.start()
    t0 = time.perf_counter()
    write_map(big, fmt, sink)
    wall = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert sink.size >= copy_bytes
    assert peak < 0.1 * copy_bytes, f"{fmt}: peak {peak / 1e6:.1f} MB in {wall:.1f} s"


def test_rest_map_download_in_every_format():
    session = Session(ReplaySource(lambda: corridor_stream(3.0), speed=None)).start()
    try:
        deadline = time.monotonic() + 10
        while session.status()["counts"]["scans"] < 29 and time.monotonic() < deadline:
            time.sleep(0.05)
        with serve(create_app(session)) as url:
            sizes = {}
            for fmt in MAP_FORMATS:
                r = requests.get(f"{url}/api/map", params={"format": fmt}, timeout=10)
                assert r.status_code == 200, r.text
                sizes[fmt] = r.content
            n = len(session.pipeline.map)
            assert len(PlyData.read(io.BytesIO(sizes["ply"]))["vertex"].data) == n
            assert PointCloud.from_fileobj(io.BytesIO(sizes["pcd"])).points == n
            assert laspy.read(io.BytesIO(sizes["las"])).header.point_count == n
            assert sizes["csv"].count(b"\n") == n + 1
            r = requests.get(f"{url}/api/map", params={"format": "pcd", "voxel": 0.2}, timeout=10)
            assert 0 < PointCloud.from_fileobj(io.BytesIO(r.content)).points < n
            bad = requests.get(f"{url}/api/map", params={"format": "obj"}, timeout=10)
            assert bad.status_code == 422
    finally:
        session.close()


def _append(store: MapStore, n: int, scan: int) -> None:
    geometry = BeamGeometry.of(np.linspace(-1.0, 1.0, n), LaserMount().matrix())
    pose = np.array([[float(scan), 0.0, 0.0]] * 2)
    store.append(scan, float(scan), 0.0, geometry, np.arange(n), np.ones(n), (scan, scan), pose)


def test_a_snapshot_is_unaffected_by_later_appends_and_shares_finished_chunks():
    live = MapStore(chunk_size=100)
    for scan in range(5):
        _append(live, 45, scan)  # 225 points: two full chunks and 25 in the open one
    snap = live.snapshot()
    assert len(snap) == 225 and snap.chunks[:2] == live.chunks[:2]
    assert snap.chunks[0] is live.chunks[0]  # shared, not copied
    assert snap.chunks[2] is not live.chunks[2] and snap.chunks[2].size == 25
    for scan in range(5, 9):
        _append(live, 45, scan)  # fills the open chunk and opens another
    assert len(snap) == 225 and len(live) == 405
    np.testing.assert_array_equal(np.unique(snap.field("scan")), np.arange(5))
    whole = [b"".join(iter_map(snap, fmt)[1]) for fmt in ("ply", "csv")]
    for fmt, data in zip(("ply", "csv"), whole, strict=True):
        out = io.BytesIO()
        write_map(snap, fmt, out)
        assert out.getvalue() == data  # the streamed bytes are the written file
    assert len(PlyData.read(io.BytesIO(whole[0]))["vertex"]) == 225
    las = b"".join(iter_map(snap, "las")[1])
    assert laspy.read(io.BytesIO(las)).header.point_count == 225
