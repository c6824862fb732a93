"""The panel's map tools, per browser: Measure, Sections and the floor-plan view.

- **Measure** (this browser's scene only): *Pick two points* turns clicks in the scene into
  picks; each click snaps to the nearest map point shown (:func:`web.measure.snap`, within
  :data:`SNAP_PX` pixels of this browser's camera, :func:`snap_tolerance_per_m`); after
  two, the distance and dx, dy, dz show in the folder and as a line with a label in the
  scene. *Clear* removes them.
- **Sections** (shared by every browser, as the view is): a height band and a clip box
  (bounds in metres, world frame), and *Hide ceiling*, which sets the band from below the
  floor to 0.2 m under the ceiling height found.
- **Floor plan**: this browser's camera looks straight down on the whole map
  (:func:`web.measure.plan_view`), with a metre grid and a scale bar; the ceiling is cut
  (the band is set from the floor to 0.3 m under the ceiling) so walls and corners show.
  *3D view* brings the camera back behind the robot and the band as it was.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any, Protocol

import numpy as np
import viser

from web.measure import (
    SNAP_TOL_PER_M,
    Measurement,
    plan_view,
    scale_bar_length,
    scale_bar_segments,
    snap,
)

MEASURE_RGB = (255, 230, 0)
PLAN_RGB = (20, 20, 20)
#: Hide ceiling: the band ends this far [m] under the ceiling (the floor plan: further).
CEILING_CLEARANCE_M = 0.2
PLAN_CLEARANCE_M = 0.3
DEFAULT_CEILING_M = 2.8
#: A click snaps among the map points within this many pixels [px] of the ray's nearest one.
SNAP_PX = 4.0


def snap_tolerance_per_m(fov_rad: float, image_height_px: int) -> float:
    """The snap tolerance per metre along a click ray [m/m]: :data:`SNAP_PX` pixels of a
    perspective camera with vertical field of view ``fov_rad`` [rad] over
    ``image_height_px`` rows span SNAP_PX * 2 tan(fov / 2) / H metres per metre of distance
    (focal length f = H / (2 tan(fov / 2)) [px]). Before the browser reported its size
    (H = 0): :data:`web.measure.SNAP_TOL_PER_M`."""
    if image_height_px <= 0:
        return SNAP_TOL_PER_M
    return SNAP_PX * 2.0 * math.tan(fov_rad / 2.0) / image_height_px


class ToolHost(Protocol):
    """What the tools need of the viewer (:class:`web.viewer.Viewer`)."""

    view: Any

    def set_view(self, view: Any) -> None:
        """Apply new view settings to every browser."""

    def shown_points(self) -> np.ndarray:
        """The map points the browsers show now (N, 3) [m]."""

    def ceiling_m(self) -> float | None:
        """The ceiling height found [m], None before there is one."""

    def map_extent(self) -> tuple[float, float, float, float] | None:
        """(x_min, x_max, y_min, y_max) of the map [m], None while it is empty."""

    def robot_pose(self) -> tuple[float, float, float]:
        """The robot's pose (x [m], y [m], theta [rad])."""


def ceiling_band_top(ceiling: float | None, clearance: float) -> float:
    """The band's top [m] that cuts the ceiling: ``clearance`` under it."""
    return (ceiling if ceiling is not None else DEFAULT_CEILING_M) - clearance


class ToolFolders:
    """The Measure, Sections and Floor plan folders of one browser's panel."""

    def __init__(self, client: viser.ClientHandle, gui: viser.GuiApi, host: ToolHost) -> None:
        self.client = client
        self.host = host
        self.picks: list[np.ndarray] = []
        self.measurement: Measurement | None = None
        self._picking = False
        self._saved_band: tuple[bool, float, float] | None = None
        self.view_handles: dict[str, Any] = {}
        h = self.view_handles
        view = host.view
        with gui.add_folder("Measure"):
            pick = gui.add_button("Pick two points", icon=viser.Icon.RULER_MEASURE)
            pick.on_click(lambda _: self.start_picking())
            clear = gui.add_button("Clear measurement", icon=viser.Icon.ERASER)
            clear.on_click(lambda _: self.clear())
            self.measure_markdown = gui.add_markdown("Click *Pick two points*, then the map.")
        with gui.add_folder("Sections"):
            h["band_on"] = gui.add_checkbox("Height band", view.band_on)
            h["band_min"] = gui.add_slider("Band bottom [m]", -0.5, 5.0, 0.05, view.band_min)
            h["band_max"] = gui.add_slider("Band top [m]", -0.5, 5.0, 0.05, view.band_max)
            hide = gui.add_button("Hide ceiling", icon=viser.Icon.EYE_OFF)
            hide.on_click(lambda _: self.hide_ceiling())
            h["box_on"] = gui.add_checkbox("Clip box", view.box_on)
            for key, label in (
                ("box_x_min", "Box x min [m]"),
                ("box_x_max", "Box x max [m]"),
                ("box_y_min", "Box y min [m]"),
                ("box_y_max", "Box y max [m]"),
            ):
                h[key] = gui.add_number(label, getattr(view, key), step=0.1)
        with gui.add_folder("Floor plan"):
            plan = gui.add_button("Floor plan (top-down)", icon=viser.Icon.MAP)
            plan.on_click(lambda _: self.floor_plan())
            back = gui.add_button("3D view", icon=viser.Icon.VIEW_360)
            back.on_click(lambda _: self.view_3d())
            self.plan_markdown = gui.add_markdown("")

    # -- Measure ----------------------------------------------------------------------------
    def start_picking(self) -> None:
        """The next two clicks in this browser's scene pick the points."""
        self.clear()
        if not self._picking:
            self.client.scene.on_click()(self._on_click)
            self._picking = True
        self.measure_markdown.content = "Click the first point."

    def _on_click(self, event: viser.SceneClickEvent) -> None:
        self.pick(np.array(event.ray_origin), np.array(event.ray_direction))

    def pick(self, origin: np.ndarray, direction: np.ndarray) -> np.ndarray | None:
        """Snap a click ray to a map point and take it; after the second, measure."""
        points = self.host.shown_points()
        cam = self.client.camera
        known = cam.update_timestamp != 0.0  # the browser has reported its camera
        tol = snap_tolerance_per_m(cam.fov, cam.image_height) if known else SNAP_TOL_PER_M
        i = snap(points, origin, direction, tol)
        if i is None:
            self.measure_markdown.content = "No map point there: click on the map."
            return None
        p = points[i].astype(float)
        self.picks.append(p)
        scene = self.client.scene
        scene.add_point_cloud(
            "/measure/points",
            np.array(self.picks, dtype=np.float32),
            np.array(MEASURE_RGB, dtype=np.uint8),
            point_size=0.08,
            point_shape="circle",
        )
        if len(self.picks) == 1:
            self.measure_markdown.content = (
                f"First point ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) m: click the second."
            )
            return p
        m = Measurement(self.picks[0], self.picks[1])
        self.measurement = m
        scene.add_line_segments(
            "/measure/line",
            np.array([[m.a, m.b]], dtype=np.float32),
            np.array(MEASURE_RGB, dtype=np.uint8),
            thickness=3.0,
            thickness_units="screen",
        )
        scene.add_label("/measure/label", f"{m.distance:.3f} m", position=(m.a + m.b) / 2.0)
        self.measure_markdown.content = m.text()
        self._stop_picking()
        return p

    def _stop_picking(self) -> None:
        if self._picking:
            self.client.scene.remove_click_callback("all")
            self._picking = False

    def clear(self) -> None:
        """Remove the measurement and its picks."""
        self._stop_picking()
        self.picks.clear()
        self.measurement = None
        for name in ("/measure/points", "/measure/line", "/measure/label"):
            self.client.scene.remove_by_name(name)
        self.measure_markdown.content = "Click *Pick two points*, then the map."

    # -- Sections ---------------------------------------------------------------------------
    def hide_ceiling(self) -> None:
        """Band from below the floor to just under the ceiling (every browser)."""
        top = ceiling_band_top(self.host.ceiling_m(), CEILING_CLEARANCE_M)
        self.host.set_view(replace(self.host.view, band_on=True, band_min=-0.5, band_max=top))

    # -- Floor plan -------------------------------------------------------------------------
    def floor_plan(self) -> None:
        """Look straight down on the whole map with a metre grid and a scale bar."""
        extent = self.host.map_extent()
        if extent is None:
            self.plan_markdown.content = "The map is empty."
            return
        x0, x1, y0, y1 = extent
        cam = self.client.camera
        v = plan_view(x0, x1, y0, y1, aspect=cam.aspect if cam.aspect > 0 else 1.5)
        view = self.host.view
        if self._saved_band is None:
            self._saved_band = (view.band_on, view.band_min, view.band_max)
        top = ceiling_band_top(self.host.ceiling_m(), PLAN_CLEARANCE_M)
        self.host.set_view(replace(view, band_on=True, band_min=0.05, band_max=top))
        scene = self.client.scene
        scene.add_grid(
            "/floor_plan/grid",
            width=math.ceil(x1 - x0) + 4,
            height=math.ceil(y1 - y0) + 4,
            cell_size=1.0,
            section_size=5.0,
            plane="xy",
            position=(round((x0 + x1) / 2), round((y0 + y1) / 2), 0.01),
        )
        length = scale_bar_length(x1 - x0)
        bx, by = x0, y0 - 0.6
        scene.add_line_segments(
            "/floor_plan/scale_bar",
            scale_bar_segments(bx, by, length),
            np.array(PLAN_RGB, dtype=np.uint8),
            thickness=3.0,
            thickness_units="screen",
        )
        scene.add_label(
            "/floor_plan/scale_label", f"{length:g} m", position=(bx + length / 2, by - 0.3, 0.05)
        )
        cam.fov = v.fov
        cam.far = max(2.0 * v.height, 1000.0)
        cam.up_direction = (0.0, 1.0, 0.0)
        # position first: viser moves look_at along with a new position (keeping the view
        # direction), so the point to look at is set after it
        cam.position = (v.centre[0], v.centre[1], v.height)
        cam.look_at = (v.centre[0], v.centre[1], 0.0)
        self.plan_markdown.content = (
            f"Top-down, grid 1 m, scale bar {length:g} m; x {x0:.1f}…{x1:.1f} m, "
            f"y {y0:.1f}…{y1:.1f} m."
        )

    def view_3d(self) -> None:
        """Back to the perspective view behind the robot (and the band as it was)."""
        for name in ("/floor_plan/grid", "/floor_plan/scale_bar", "/floor_plan/scale_label"):
            self.client.scene.remove_by_name(name)
        if self._saved_band is not None:
            on, lo, hi = self._saved_band
            self.host.set_view(replace(self.host.view, band_on=on, band_min=lo, band_max=hi))
            self._saved_band = None
        x, y, theta = self.host.robot_pose()
        cam = self.client.camera
        cam.fov = math.radians(75.0)
        cam.up_direction = (0.0, 0.0, 1.0)
        back = np.array([math.cos(theta), math.sin(theta)])
        cam.position = (x - 3.0 * back[0], y - 3.0 * back[1], 1.6)
        cam.look_at = (x + 2.0 * back[0], y + 2.0 * back[1], 0.6)
        self.plan_markdown.content = ""
