"""The viewer's map tools on a finished map, in a real browser (Debian's chromium driven by
Playwright): the landmark gate, the Export button, the floor plan, measuring, sections and
the true trajectory of a simulated recording.

The session replays the sample recording (``recordings/sample_corridor.mcap``: a simulated
two-pass drive of fiee_corridor, walls, doors, corners) as fast as it takes the events,
*before* the browser opens: the map, the landmarks and so what the page is sent are fixed,
and each test waits only for the one change it makes (a slider, a button) to reach the
session, the scene and the page's websocket (decoded with :mod:`web.wire`). The map is shown
as 0.1 m voxels only (no full-resolution nodes): a light page for software WebGL.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from plyfile import PlyData

from server.app.api.app import create_app
from server.app.session import Session
from server.app.sources.replay import ReplaySource
from server.core.landmarks.detection import detect
from server.io.recording import RecordingReader
from server.io.replay import replay_events_factory, replay_params
from server.sim.harness import CHROMIUM, serve
from tests.test_viewer_browser import Browser, press, wait_for
from web.measure import SNAP_TOL_M, PlanView, plan_view, snap
from web.tools import SNAP_PX, snap_tolerance_per_m
from web.viewer import Viewer, truth_until

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "recordings" / "sample_corridor.mcap"
OUTPUT = ROOT / "test-output"
VOXEL_M = 0.1
#: Bytes of one line segment (float32 (2, 3)) and of one marker point (viser's default
#: float16 xyz) in a node's ``points``.
SEGMENT_BYTES, MARKER_BYTES = 24, 6

pytestmark = [
    pytest.mark.skipif(
        not CHROMIUM.exists(), reason="needs Debian's chromium: apt-get install -y chromium"
    ),
    pytest.mark.timeout(600),
]


class MapStack:
    """The sample replayed to its end, then the REST API and the viewer over the session."""

    def __init__(self, tmp: Path) -> None:
        reader = RecordingReader(SAMPLE)
        self.source = ReplaySource(replay_events_factory(SAMPLE), speed=None, label=SAMPLE.name)
        self.session = Session(self.source, replay_params(reader, None))
        self.session.start()
        wait_for(
            lambda: self.source.finished and self.session.backlog == 0,
            timeout=180.0,
            what="the whole sample in the pipeline",
        )
        self._servers = ExitStack()
        url = self._servers.enter_context(serve(create_app(self.session)))
        self.http = httpx.Client(base_url=url, timeout=10)
        self.truth = reader.truth()
        self.viewer = Viewer(self.session, port=0, export_dir=tmp, truth=self.truth).start()
        self.view = replace(self.viewer.view, voxel_m=VOXEL_M, full_res_s=0.0)
        self.viewer.set_view(self.view)
        with self.session.reading() as p:
            self.points = len(p.map)
            self.final = p.landmarks()
        wait_for(
            lambda: (
                self.viewer.voxels.voxel_m == VOXEL_M  # the view applied
                and self.viewer.voxels.backlog == 0
                and self.viewer.voxels.voxel_count > 0
            ),
            timeout=60.0,
            what="every map point voxelized",
        )
        self.voxels = self.viewer.voxels.voxel_count
        wait_for(lambda: self.viewer.landmarks.landmarks is self.final, what="the landmarks drawn")

    def close(self) -> None:
        self.http.close()
        self.viewer.close()
        self._servers.close()
        self.session.close()


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[MapStack]:
    s = MapStack(tmp_path_factory.mktemp("map-tools"))
    yield s
    s.close()


@pytest.fixture(scope="module")
def page(stack: MapStack, context: Any) -> Browser:
    """The operator's page, observing what its websocket receives; ``panel_id`` names its
    panel. It is ready once it holds every voxel of the map."""
    before = set(stack.viewer.panels)
    b = Browser(context, stack.viewer.url, observe=True)
    b.panel_id = wait_for(lambda: set(stack.viewer.panels) - before, what="its panel").pop()
    wait_for(
        lambda: voxels_received(b) == stack.viewer.voxels.voxel_count,
        timeout=60.0,
        what="every voxel in the page",
        page=b.page,
    )
    notice = b.page.locator(".mantine-Notification-closeButton")  # "software WebGL"
    for i in range(notice.count()):
        notice.nth(i).dispatch_event("click")  # no wait for a composited frame
    return b


def voxels_received(b: Browser) -> int:
    """Points the page holds in voxel tiles (the latest cloud sent per tile)."""
    return sum(n for name, n in b.points.items() if name.startswith("/map/voxels/"))


def shown_if(viewer: Viewer, condition: Callable[[np.ndarray], bool]) -> tuple[np.ndarray] | None:
    """(the points the viewer shows,) once there are some and they meet ``condition``."""
    shown = viewer.shown_points()
    return (shown,) if len(shown) and condition(shown) else None


def test_landmark_gate_slider_changes_walls_drawn_and_params(
    stack: MapStack, page: Browser
) -> None:
    """k_pp moved in the browser: GET /api/params shows it, the walls and corners are
    re-detected with it, redrawn in the scene and received by the page."""
    walls, corners = len(stack.final.walls), len(stack.final.corners)
    assert walls >= 10 and corners >= 1
    assert page.sizes["/landmarks/walls"] == walls * SEGMENT_BYTES
    assert page.sizes["/landmarks/corners"] == corners * MARKER_BYTES
    with stack.session.reading() as p:
        gate = p.params.landmarks.k_pp
        _, sequences = p.landmark_input()  # placed with the best (the smoothed) trajectory
        # the fewest key presses (0.01 each) that change what is detected
        for presses in range(1, 10):
            target = round(gate - 0.01 * presses, 2)
            expected = detect(sequences, p.params.landmarks.model_copy(update={"k_pp": target}))
            if (len(expected.walls), len(expected.corners)) != (walls, corners):
                break
    assert gate == pytest.approx(0.1)
    assert (len(expected.walls), len(expected.corners)) != (walls, corners)
    page.page.get_by_text(f"Landmarks: {walls} walls · {corners} corners").wait_for()
    page.removed.clear()
    runs = stack.session.status()["retune"]["runs"]
    thumb = page.slider_thumb("Gate k_pp")
    try:
        thumb.focus()
        for _ in range(presses):
            thumb.press("ArrowLeft")
        assert float(thumb.get_attribute("aria-valuenow")) == pytest.approx(target)
        wait_for(
            lambda: (
                stack.http.get("/api/params").json()["landmarks"]["k_pp"] == pytest.approx(target)
            ),
            what=f"GET /api/params to show k_pp {target}",
        )
        new = (len(expected.walls), len(expected.corners))
        # each key press moved the gate by 0.01: wait for the walls of the last one (a
        # gate on the way, e.g. 0.06, can give the same counts with other walls)
        wait_for(
            lambda: (
                stack.viewer.landmarks.counts == new
                and np.allclose(stack.viewer.landmarks.segments[:, :, :2], _segments(expected))
            ),
            what="the new walls drawn",
        )
        wait_for(
            lambda: page.sizes.get("/landmarks/walls") == new[0] * SEGMENT_BYTES,
            what="the new walls in the page",
            page=page.page,
        )
        if new[1] == 0:
            wait_for(
                lambda: "/landmarks/corners" in page.removed,
                what="the corners removed from the page",
                page=page.page,
            )
        page.page.get_by_text(f"Landmarks: {new[0]} walls · {new[1]} corners").wait_for()
    finally:
        thumb.blur()  # the browser is done editing: the server's value is shown again
        stack.http.patch("/api/params", json={"landmarks": {"k_pp": gate}})

    # a detection gate re-runs no history (no estimate reads it, server.app.retune): the
    # walls come back as they were, the map and its voxels untouched
    seen: dict[str, Any] = {}

    def restored() -> bool:
        seen.update(
            k_pp=stack.session.params.landmarks.k_pp,
            retune=stack.session.status()["retune"],
            voxel_backlog=stack.viewer.voxels.backlog,
            voxels=(stack.viewer.voxels.voxel_count, stack.voxels),
            landmarks=(stack.viewer.landmarks.counts, (walls, corners)),
        )
        if seen["k_pp"] != gate:  # a slider event that came late
            stack.http.patch("/api/params", json={"landmarks": {"k_pp": gate}})
            return False
        return (
            seen["retune"]["state"] != "running"
            and seen["voxel_backlog"] == 0
            and seen["voxels"][0] == seen["voxels"][1]
            and seen["landmarks"][0] == seen["landmarks"][1]
        )

    try:
        wait_for(restored, timeout=120.0, what="the walls back to the gate in force, redrawn")
    except AssertionError as exc:  # say which part never came back
        raise AssertionError(f"{exc}; last seen: {seen}") from None
    assert seen["retune"]["runs"] == runs, seen["retune"]
    wait_for(
        lambda: page.sizes.get("/landmarks/walls") == walls * SEGMENT_BYTES,
        timeout=120.0,
        what="the page's walls as they were",
        page=page.page,
    )


def _segments(landmarks: Any) -> np.ndarray:
    return np.array([[w.line.start, w.line.end] for w in landmarks.walls])


def test_true_trajectory_beside_the_estimate_and_its_toggle(stack: MapStack, page: Browser) -> None:
    """A simulated recording's /truth/pose drawn as /trajectories/truth as far as the
    estimate has come (here: all of it), in the page; the View folder's toggle hides it."""
    with stack.session.reading() as p:
        t_estimate = float(p.trajectory.array[-1, 0])
    shown = truth_until(stack.truth, t_estimate)
    assert len(stack.truth) > 900 and len(shown) >= len(stack.truth) - 1
    truth = wait_for(lambda: stack.viewer.trajectories["truth"].handle, what="the truth drawn")
    assert np.allclose(truth.points[:, 0, :2], shown[:-1]) and truth.visible
    wait_for(
        lambda: page.sizes.get("/trajectories/truth") == (len(shown) - 1) * SEGMENT_BYTES,
        what="the true trajectory in the page",
        page=page.page,
    )
    check = page.page.locator("label", has_text="Trajectory: truth").first.get_attribute("for")
    toggle = page.page.locator(f"[id='{check}']")
    try:
        toggle.focus()
        toggle.press("Space")
        wait_for(lambda: not truth.visible, what="the truth hidden")
        assert stack.viewer.trajectories["ekf"].handle.visible
    finally:
        stack.viewer.set_view(stack.view)
    wait_for(lambda: truth.visible, what="the truth shown again")


def test_export_button_writes_the_map(stack: MapStack, page: Browser) -> None:
    """Export map (PLY) writes every map point, exactly as the pipeline holds it."""
    before = set(stack.viewer.export_dir.glob("map-*.ply"))
    press(page.page.get_by_role("button", name="Export map (PLY)"))
    page.page.get_by_text("Map written to").wait_for()
    (path,) = set(stack.viewer.export_dir.glob("map-*.ply")) - before
    page.page.get_by_text(path.name, exact=False).first.wait_for()
    vertex = PlyData.read(str(path))["vertex"].data
    with stack.session.reading() as p:
        xyz, t = p.map.field("xyz").copy(), p.map.field("t").copy()
    assert len(vertex) == len(xyz) == stack.points > 100_000
    got = np.column_stack([vertex["x"], vertex["y"], vertex["z"]])
    assert np.array_equal(got, xyz)
    assert np.array_equal(vertex["t"], t.astype(vertex["t"].dtype))


def screen_xy(v: PlanView, box: dict[str, float], p: np.ndarray) -> tuple[float, float]:
    """Where world point ``p`` appears on the canvas ``box`` [px] seen by the floor-plan
    camera ``v`` (above c = (x, y, h), looking along -z, +y up on the screen, vertical field
    of view ``fov``): ndc = (p - c)_xy / ((h - p_z) tan(fov / 2)), x also divided by the
    canvas's aspect ratio."""
    half = (v.height - p[2]) * math.tan(v.fov / 2.0)
    ndc_x = (p[0] - v.centre[0]) / (half * box["width"] / box["height"])
    ndc_y = (p[1] - v.centre[1]) / half
    return (
        float(box["x"] + (ndc_x + 1.0) / 2.0 * box["width"]),
        float(box["y"] + (1.0 - ndc_y) / 2.0 * box["height"]),
    )


def test_floor_plan_measure_and_sections(stack: MapStack, page: Browser) -> None:
    """The floor plan from above (metre grid, scale bar, ceiling cut); two clicks at the
    screen positions of two map points measured, snapped to shown map points, with the
    distance in the panel and a line in the page; back to 3D; a clip box and Hide ceiling
    change the points drawn and received. The floor-plan screenshot goes to test-output/."""
    viewer, panel = stack.viewer, stack.viewer.panels[page.panel_id]
    cam = panel.client.camera
    try:
        press(page.page.get_by_role("button", name="Floor plan (top-down)"))
        page.page.get_by_text("Top-down, grid 1 m, scale bar").first.wait_for()
        # the browser reports its camera once it moved there
        wait_for(lambda: cam.position[2] > 50.0, what="the camera above the map", page=page.page)
        assert cam.fov == pytest.approx(math.radians(8.0), abs=1e-3)
        assert {"/floor_plan/grid", "/floor_plan/scale_bar"} <= page.nodes
        top = viewer.ceiling_m() - 0.3
        assert viewer.view.band_on and viewer.view.band_max == pytest.approx(top)
        (shown,) = wait_for(
            lambda: shown_if(viewer, lambda s: s[:, 2].max() <= top), what="the cut"
        )
        assert len(shown) < viewer.voxels.voxel_count
        wait_for(
            lambda: voxels_received(page) == len(shown),
            what="the page to hold only the band",
            page=page.page,
        )

        # two floor points 12 m apart along the corridor, at their screen positions
        floor = shown[shown[:, 2] < 0.3]
        a = floor[np.argmin(np.abs(floor[:, 0] - 3.0) + np.abs(floor[:, 1]))]
        b = floor[np.argmin(np.abs(floor[:, 0] - 15.0) + np.abs(floor[:, 1]))]
        box = page.page.locator("canvas").first.bounding_box()
        plan = plan_view(*viewer.map_extent(), aspect=box["width"] / box["height"])
        press(page.page.get_by_role("button", name="Pick two points"))
        page.page.get_by_text("Click the first point.").wait_for()
        page.page.mouse.click(*screen_xy(plan, box, a))
        page.page.get_by_text("click the second").first.wait_for()
        page.page.mouse.click(*screen_xy(plan, box, b))
        m = wait_for(lambda: panel.tools.measurement, what="the measurement", page=page.page)
        # the ray misses the target by the click's error (up to SNAP_PX pixels from this
        # high), the point nearest the ray may be as far off again, and the one taken is
        # within the snap's tolerance (SNAP_PX pixels) of that
        k = snap_tolerance_per_m(cam.fov, cam.image_height)
        tol = SNAP_TOL_M + 3 * k * plan.height
        for picked, target in ((m.a, a), (m.b, b)):
            assert np.min(np.linalg.norm(shown - picked, axis=1)) < 1e-6  # a map point shown
            assert np.linalg.norm(picked[:2] - target[:2]) < tol
        assert m.distance == pytest.approx(float(np.linalg.norm(m.b - m.a)))
        assert m.distance == pytest.approx(float(np.linalg.norm(b - a)), abs=2 * tol)
        page.page.get_by_text(f"Distance: {m.distance:.3f} m").wait_for()
        wait_for(
            lambda: (
                page.sizes.get("/measure/line") == SEGMENT_BYTES
                and page.sizes.get("/measure/points") == 2 * MARKER_BYTES
            ),
            what="the measured line in the page",
            page=page.page,
        )
        OUTPUT.mkdir(exist_ok=True)
        page.page.screenshot(path=str(OUTPUT / "floor_plan.png"))

        press(page.page.get_by_role("button", name="3D view"))
        wait_for(lambda: cam.position[2] < 5.0, what="the camera back behind the robot")
        assert viewer.view.band_on == stack.view.band_on
        press(page.page.get_by_role("button", name="Clear measurement"))
        wait_for(lambda: panel.tools.measurement is None, what="the measurement cleared")
        wait_for(lambda: "/measure/line" in page.removed, what="the line removed", page=page.page)

        # a clip box: the points with x <= 5 m
        field = page.page.locator("label", has_text="Box x max [m]").first.get_attribute("for")
        box_max = page.page.locator(f"[id='{field}']")
        box_max.fill("5")
        box_max.press("Enter")
        wait_for(lambda: viewer.view.box_x_max == 5.0, what="box x max 5 m")
        check = page.page.locator("label", has_text="Clip box").first.get_attribute("for")
        page.page.locator(f"[id='{check}']").focus()
        page.page.locator(f"[id='{check}']").press("Space")
        wait_for(lambda: viewer.view.box_on, what="the clip box on")
        (clipped,) = wait_for(
            lambda: shown_if(viewer, lambda s: s[:, 0].max() <= 5.0), what="the points beyond"
        )
        wait_for(
            lambda: voxels_received(page) == len(clipped),
            what="the page to hold only the box",
            page=page.page,
        )

        # Hide ceiling: the band from below the floor to 0.2 m under the ceiling
        press(page.page.get_by_role("button", name="Hide ceiling"))
        wait_for(lambda: viewer.view.band_on, what="the band on")
        ceiling = viewer.ceiling_m()
        assert viewer.view.band_max == pytest.approx(ceiling - 0.2)
        (kept,) = wait_for(
            lambda: shown_if(viewer, lambda s: s[:, 2].max() <= ceiling - 0.2), what="no ceiling"
        )
        assert len(kept) < len(clipped)
        wait_for(
            lambda: voxels_received(page) == len(kept),
            what="the page without the ceiling",
            page=page.page,
        )
    finally:
        viewer.set_view(stack.view)
        panel.tools.view_3d()
        panel.tools.clear()
    wait_for(
        lambda: voxels_received(page) == viewer.voxels.voxel_count,
        what="the whole map back in the page",
        page=page.page,
    )


@pytest.mark.parametrize(
    ("fov_deg", "rows", "distance_m"),
    [(8.0, 720, 164.0), (50.0, 720, 5.0), (75.0, 1080, 12.0)],  # floor plan, 3D views
)
def test_snap_tolerance_is_a_few_pixels_at_any_distance_and_field_of_view(
    fov_deg: float, rows: int, distance_m: float
) -> None:
    """A point off the click ray by the tolerance at distance s projects SNAP_PX pixels
    from the ray's pixel (pinhole camera, focal length H / (2 tan(fov / 2)) px), from the
    floor plan's height with its narrow field of view to a close 3D view; and the snap
    takes a point 3 px off the ray in front of one on it, but not one 6 px off."""
    fov = math.radians(fov_deg)
    k = snap_tolerance_per_m(fov, rows)
    focal_px = rows / (2.0 * math.tan(fov / 2.0))
    assert focal_px * (k * distance_m) / distance_m == pytest.approx(SNAP_PX)
    origin, down = np.array([0.0, 0.0, distance_m]), np.array([0.0, 0.0, -1.0])
    on_ray = np.array([0.0, 0.0, 0.0])
    s_near = distance_m - 0.5  # a point 0.5 m above the floor: nearer along the ray
    for off_px, taken in ((3.0, 1), (6.0, 0)):
        nearer = np.array([SNAP_TOL_M + off_px * s_near / focal_px, 0.0, 0.5])
        assert snap(np.array([on_ray, nearer]), origin, down, k) == taken
