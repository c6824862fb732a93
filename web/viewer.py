"""The browser viewer: a viser server showing one session's map, robot and trajectories.

``Viewer(session).start()`` serves the page on http://host:port (viser ships its own
client build; the page loads nothing from outside the machine). One daemon thread runs
:meth:`Viewer._tick` at ``rate_hz``; each tick

1. holds the pipeline still for a moment and copies the pose, the map chunks whose
   ``version`` changed, and (less often) the trajectories and plot series;
2. outside the lock: moves ``/robot`` (:class:`web.robot_mesh.RobotModel`), re-sends the
   changed chunks (:class:`web.scene.MapLayer`), redraws the trajectories;
3. brings every browser's panel (:class:`web.controls.ControlPanel`) in step with
   ``session.params`` — whoever changed them, a slider or ``PATCH /api/params`` — and
   with the shared view settings, and refreshes Status and Plots.

The viewer only reads the session and calls its public methods; it never steps the
pipeline or talks to a device.
"""

from __future__ import annotations

import logging
import threading
import time
from datetime import datetime
from pathlib import Path

import numpy as np
import viser

from server.app.auth import TokenGuard
from server.app.session import Session
from server.core.pipeline import Pipeline
from server.io.export import write_map
from web.controls import ControlPanel, PlotData, ViewState, status_text
from web.robot_mesh import RobotModel
from web.scene import MapLayer, MapStyle, TrajectoryLayer

log = logging.getLogger(__name__)

#: Trajectories are redrawn, Status refreshed and Plots redrawn at these rates [Hz].
TRAJECTORY_HZ = 2.0
STATUS_HZ = 5.0
PLOT_HZ = 1.0
#: Plots show at most this many samples per series.
PLOT_POINTS = 600

TRAJECTORY_COLORS = {
    "ekf": (220, 40, 40),
    "odometry": (30, 120, 220),
    "northstar": (40, 170, 60),
}


class Viewer:
    """See the module docstring. ``start()`` it, ``close()`` it."""

    def __init__(
        self,
        session: Session,
        host: str = "127.0.0.1",
        port: int = 8080,
        rate_hz: float = 20.0,
        export_dir: Path | str = "recordings",
        guard: TokenGuard | None = None,
    ) -> None:
        if not 0.0 < rate_hz <= 100.0:
            raise ValueError(f"rate_hz must be in (0, 100], got {rate_hz}")
        self.session = session
        self.host = host
        self.requested_port = port
        self.rate_hz = rate_hz
        self.export_dir = Path(export_dir)
        #: When it requires a token, each browser's robot-moving and parameter-changing
        #: controls stay locked until the token is typed into its Operator folder.
        self.guard = guard
        self.view = ViewState()
        self.server: viser.ViserServer | None = None
        self.panels: dict[int, ControlPanel] = {}
        self._panels_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._due: dict[str, float] = {}

    # -- life cycle ------------------------------------------------------------------------
    def start(self) -> Viewer:
        """Bind the server, build the scene, start the update thread."""
        server = viser.ViserServer(host=self.host, port=self.requested_port, verbose=False)
        self.server = server
        # No share button: sharing goes through an outside relay; everything stays local.
        server.gui.configure_theme(control_width="medium", show_logo=False, show_share_button=False)
        server.gui.main_panel.dock_right()
        # Behind the start pose, inside the corridor, looking along +x.
        server.initial_camera.position = (-2.0, -0.6, 1.6)
        server.initial_camera.look_at = (2.0, 0.0, 0.6)
        server.initial_camera.up = (0.0, 0.0, 1.0)
        scene = server.scene
        scene.set_up_direction("+z")
        self.grid = scene.add_grid(
            "/grid", cell_size=0.5, section_size=1.0, plane="xy", infinite_grid=True
        )
        params = self.session.params
        self.robot = RobotModel(scene, params.robot.layout(), params.laser.mount)
        self.map = MapLayer(scene, MapStyle(point_size=self.view.point_size))
        self.trajectories = {
            name: TrajectoryLayer(scene, f"/trajectories/{name}", rgb)
            for name, rgb in TRAJECTORY_COLORS.items()
        }
        self._applied_view = ViewState()
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)
        self._thread = threading.Thread(target=self._loop, name="viewer", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the update thread and the server."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self.server is not None:
            self.server.stop()

    @property
    def port(self) -> int:
        """The port actually bound (viser moves on if the requested one is taken)."""
        if self.server is None:
            raise RuntimeError("the viewer is not started")
        return self.server.get_port()

    @property
    def url(self) -> str:
        """The page's address."""
        return f"http://{self.host}:{self.port}"

    # -- browsers --------------------------------------------------------------------------
    def _on_connect(self, client: viser.ClientHandle) -> None:
        panel = ControlPanel(client, self)
        if self.guard is not None and self.guard.required:
            panel.set_locked(True)
        with self._panels_lock:
            self.panels[client.client_id] = panel
        self._due.clear()  # the next tick fills the new panel's Status and Plots

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._panels_lock:
            self.panels.pop(client.client_id, None)

    def _panels(self) -> list[ControlPanel]:
        with self._panels_lock:
            return list(self.panels.values())

    # -- operator actions shared by every panel -----------------------------------------------
    def set_view(self, view: ViewState) -> None:
        """Change what every browser shows (applied by the next tick)."""
        self.view = view

    def export_map(self) -> Path:
        """Write the map as binary PLY into ``export_dir``; return the file's path."""
        self.export_dir.mkdir(parents=True, exist_ok=True)
        path = self.export_dir / f"map-{datetime.now():%Y%m%d-%H%M%S-%f}.ply"
        with path.open("wb") as out, self.session.reading() as p:
            write_map(p.map, "ply", out)
        return path

    # -- the update loop -----------------------------------------------------------------------
    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self._tick()
            except Exception:  # keep the viewer alive; the log says what failed
                log.exception("viewer update failed")
            next_t += period
            delay = next_t - time.monotonic()
            if delay < 0.0:  # fell behind: do not try to catch up
                next_t, delay = time.monotonic(), 0.0
            self._stop.wait(delay)

    def _is_due(self, what: str, hz: float, now: float) -> bool:
        if now >= self._due.get(what, 0.0):
            self._due[what] = now + 1.0 / hz
            return True
        return False

    def _tick(self) -> None:
        assert self.server is not None
        now = time.monotonic()
        draw_trajectories = self._is_due("trajectories", TRAJECTORY_HZ, now)
        draw_plots = self._is_due("plots", PLOT_HZ, now)
        with self.session.reading() as p:
            pose = p.pose.copy()
            changed = self.map.snapshot(p.map)
            trajectories = (
                {
                    "ekf": p.trajectory.array[:, 1:3].copy(),
                    "odometry": p.odometry_trajectory.array[:, 1:3].copy(),
                    "northstar": p.northstar_trajectory.array[:, 1:3].copy(),
                }
                if draw_trajectories
                else {}
            )
            plots = plot_data(p) if draw_plots else None
        params = self.session.params

        self._apply_view()
        self.robot.rebuild(params.robot.layout(), params.laser.mount)
        self.robot.set_pose(float(pose[0]), float(pose[1]), float(pose[2]))
        with self.server.atomic():
            self.map.apply(changed)
        if changed:
            self.server.flush()  # new points go out now, not at the next send window
        for name, poses in trajectories.items():
            self.trajectories[name].update(poses)

        panels = self._panels()
        status = (
            status_text(self.session.status()) if self._is_due("status", STATUS_HZ, now) else None
        )
        for panel in panels:
            panel.sync(params, self.view)
            if status is not None:
                panel.show_status(status)
            if plots is not None:
                panel.show_plots(plots)

    def _apply_view(self) -> None:
        view, old = self.view, self._applied_view
        if view == old:
            return
        self.map.restyle(MapStyle(color_mode=view.color_mode, point_size=view.point_size))
        self.map.set_visible(view.show_map)
        self.robot.visible = view.show_robot
        self.grid.visible = view.show_grid
        self.trajectories["ekf"].set_visible(view.show_ekf)
        self.trajectories["odometry"].set_visible(view.show_odometry)
        self.trajectories["northstar"].set_visible(view.show_northstar)
        self._applied_view = view


def plot_data(p: Pipeline) -> PlotData:
    """The x, y, theta series of odometry, NorthStar and EKF on the EKF's time base.

    Up to :data:`PLOT_POINTS` EKF poses, evenly spread; odometry and NorthStar are
    interpolated to those times (held at their first/last pose outside their own span;
    before the first NorthStar pose its series repeats the EKF's). theta in degrees.
    """
    ekf = p.trajectory.array
    if len(ekf) < 2:
        zeros = np.zeros(2)
        return PlotData(zeros, {k: (zeros, zeros, zeros) for k in ("x", "y", "theta")})
    idx = np.unique(np.linspace(0, len(ekf) - 1, min(len(ekf), PLOT_POINTS)).astype(int))
    e = ekf[idx]
    t = e[:, 0]
    odo = p.odometry_trajectory.interpolate(t) if len(p.odometry_trajectory) else e[:, 1:]
    ns = p.northstar_trajectory.interpolate(t) if len(p.northstar_trajectory) else e[:, 1:]
    series = {
        "x": (odo[:, 0], ns[:, 0], e[:, 1]),
        "y": (odo[:, 1], ns[:, 1], e[:, 2]),
        "theta": tuple(np.degrees(a) for a in (odo[:, 2], ns[:, 2], e[:, 3])),
    }
    return PlotData(t.copy(), series)  # type: ignore[arg-type]
