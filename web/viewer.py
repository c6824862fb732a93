"""The browser viewer: a viser server showing one session's map, robot and trajectories.

``Viewer(session).start()`` serves the page on http://host:port (viser ships its own
client build; the page loads nothing from outside the machine). One daemon thread runs
:meth:`Viewer._tick` at ``rate_hz``; each tick

1. holds the pipeline still for a moment and copies the pose, a snapshot of the map
   (:meth:`MapStore.snapshot`) and (less often) the trajectories, the plot series and the
   landmarks;
2. outside the lock: projects from the snapshot the points added since the last tick (for
   the voxel map, :class:`web.voxel_layer.VoxelLayer`) and the newest chunks that grew or
   were re-projected (full resolution for the last ``view.full_res_s`` seconds,
   :class:`web.scene.MapLayer`), moves ``/robot`` (:class:`web.robot_mesh.RobotModel`),
   voxelizes the new points, re-sends the changed full-resolution nodes (every tick) and
   the voxel tiles that changed (at :data:`VOXEL_HZ`), redraws the trajectories and, when the
   pipeline re-detected them, the walls and corners
   (:class:`web.landmark_layer.LandmarkLayer`);
3. brings every browser's panel (:class:`web.controls.ControlPanel`) in step with
   ``session.params`` — whoever changed them, a slider or ``PATCH /api/params`` — and
   with the shared view settings (colours, level of detail, sections), and refreshes
   Status, the recording line and Plots.

What a browser holds grows with the mapped surface (voxels), not with time; the
full-resolution map stays in the pipeline for exports and the API. The viewer only reads
the session and calls its public methods; it never steps the pipeline or talks to a device.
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
from server.core.mapping.mapstore import MapStore
from server.core.navigation import Navigator
from server.core.pipeline import Pipeline
from server.io.export import write_map
from web.colouring import MapStyle, time_span
from web.controls import (
    NAV_STATES,
    ControlPanel,
    PlotData,
    Recordings,
    ViewState,
    status_text,
)
from web.landmark_layer import LandmarkLayer
from web.robot_mesh import RobotModel
from web.scene import MapLayer, TrajectoryLayer, decimated
from web.timeline import ReplayControl
from web.voxel_layer import VoxelLayer

log = logging.getLogger(__name__)

#: Trajectories are redrawn, Status refreshed and Plots redrawn at these rates [Hz].
TRAJECTORY_HZ = 2.0
STATUS_HZ = 5.0
PLOT_HZ = 1.0
#: Landmarks are fetched (re-detected when the map grew or their parameters changed) and
#: redrawn at this rate [Hz].
LANDMARK_HZ = 2.0
#: Voxel tiles that gained voxels are re-sent at this rate [Hz] (the newest points are on
#: their way at every tick as full-resolution nodes).
VOXEL_HZ = 2.0
#: Plots show at most this many samples per series.
PLOT_POINTS = 600

TRAJECTORY_COLORS = {
    "ekf": (220, 40, 40),
    "odometry": (30, 120, 220),
    "northstar": (40, 170, 60),
    #: the smoother's trajectory (drawn while it runs): the past as it is best known now
    "smoothed": (230, 140, 20),
}
#: The simulator's true trajectory of a replayed recording (``/truth/pose``).
TRUTH_RGB = (40, 40, 40)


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
        recordings: Recordings | None = None,
        replay: ReplayControl | None = None,
        replay_span: tuple[float, float] = (0.0, 0.0),
        truth: np.ndarray | None = None,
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
        #: The recording manager the REST routes use: the Session folder's record toggle.
        self.recordings = recordings
        #: The replay source and its time span [s] for the Replay folder's timeline.
        self.replay = replay
        self.replay_span = replay_span
        #: The true trajectory of a simulated recording (N, 4: t [s], x [m], y [m],
        #: theta [rad], the estimator's start frame), drawn as /trajectories/truth up to
        #: the estimate's newest time; empty when there is none.
        truth = np.zeros((0, 4)) if truth is None else np.asarray(truth, dtype=float)
        self.truth = truth[np.argsort(truth[:, 0], kind="stable")]
        self.view = ViewState()
        self.server: viser.ViserServer | None = None
        self.panels: dict[int, ControlPanel] = {}
        #: Clients whose disconnect ran before their connect finished (see _on_disconnect).
        self._departed: set[int] = set()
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
        self.style = MapStyle(point_size=self.view.point_size)
        self.map = MapLayer(scene, self.style)
        self.voxels = VoxelLayer(scene, self.view.voxel_m, style=self.style)
        colors = {**TRAJECTORY_COLORS, **({"truth": TRUTH_RGB} if len(self.truth) else {})}
        self.trajectories = {
            name: TrajectoryLayer(scene, f"/trajectories/{name}", rgb)
            for name, rgb in colors.items()
        }
        self.landmarks = LandmarkLayer(scene)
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
            if client.client_id in self._departed:
                self._departed.discard(client.client_id)
                return
            self.panels[client.client_id] = panel
        self._due.clear()  # the next tick fills the new panel's Status and Plots

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        """Forget the client's panel.

        viser runs both callbacks on its thread pool, so a browser closed while its panel is
        still being built (slow on a loaded machine) can be disconnected before it was
        connected: its id is remembered and ``_on_connect`` then drops the panel instead of
        keeping one that updates a closed connection forever.
        """
        with self._panels_lock:
            if self.panels.pop(client.client_id, None) is None:
                self._departed.add(client.client_id)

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
        with self.session.reading() as p:
            snapshot = p.map.snapshot()  # written outside the lock: the robot never waits
        with path.open("wb") as out:
            write_map(snapshot, "ply", out)
        return path

    # -- what the tools read (web.tools.ToolHost) ------------------------------------------------
    def shown_points(self) -> np.ndarray:
        """The map points the browsers show now (N, 3) [m]: voxels and full-resolution."""
        return np.concatenate([self.voxels.shown(), self.map.shown()])

    def ceiling_m(self) -> float | None:
        """The ceiling height found [m], None before there is one."""
        lm = self.landmarks.landmarks
        return lm.ceiling.height_m if lm is not None and lm.ceiling is not None else None

    def map_extent(self) -> tuple[float, float, float, float] | None:
        """(x_min, x_max, y_min, y_max) [m] of the voxel map, None while it is empty."""
        return self.voxels.extent()

    def robot_pose(self) -> tuple[float, float, float]:
        """The robot's pose (x [m], y [m], theta [rad])."""
        with self.session.reading() as p:
            x, y, theta = (float(v) for v in p.pose[:3])
        return x, y, theta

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
        draw_landmarks = self._is_due("landmarks", LANDMARK_HZ, now)
        self._apply_view()
        view = self.view
        with self.session.reading() as p:
            pose = p.pose.copy()
            store = p.map.snapshot()  # projected below, outside the lock
            along = view.color_mode == "along-track σ"  # copied only when it colours
            pose_std = p.pose_std.copy() if along else None
            trajectories = (
                {
                    "ekf": p.trajectory.array[:, 1:3].copy(),
                    "odometry": p.odometry_trajectory.array[:, 1:3].copy(),
                    "northstar": p.northstar_trajectory.array[:, 1:3].copy(),
                }
                if draw_trajectories
                else {}
            )
            smoothed = smoothed_path(p) if draw_trajectories else None
            t_estimate = float(p.trajectory.array[-1, 0]) if len(p.trajectory) else -np.inf
            plots = plot_data(p) if draw_plots else None
            landmarks = p.landmarks() if draw_landmarks else None
        if draw_trajectories and len(self.truth):
            trajectories["truth"] = truth_until(self.truth, t_estimate)
        params = self.session.params
        t_first, t_last = map_time_span(store)
        keep_from = t_last - view.full_res_s if view.full_res_s > 0 else np.inf
        changed, dropped = self.map.snapshot(store, keep_from)
        self.voxels.update(store)

        self.robot.rebuild(params.robot.layout(), params.laser.mount)
        self.robot.set_pose(float(pose[0]), float(pose[1]), float(pose[2]))
        if landmarks is not None and self.landmarks.update(landmarks):
            self.map.set_walls(self.landmarks.segments)
            self.voxels.set_walls(self.landmarks.segments)
        self.style = map_style(view, t_first, t_last, self.landmarks)
        self.map.restyle(self.style)
        self.voxels.restyle(self.style)
        if pose_std is not None:
            self.map.pose_std = self.voxels.pose_std = pose_std
        send_voxels = self._is_due("voxels", VOXEL_HZ, now)
        with self.server.atomic():
            self.map.apply(changed, dropped)
            sent = self.voxels.send() if send_voxels else 0
        if changed or dropped or sent:
            self.server.flush()  # new points go out now, not at the next send window
        for name, poses in trajectories.items():
            self.trajectories[name].update(poses)
        if smoothed is not None:
            self.trajectories["smoothed"].update(*smoothed)
        elif draw_trajectories:
            self.trajectories["smoothed"].clear()

        panels = self._panels()
        status_due = self._is_due("status", STATUS_HZ, now)
        status = status_text(self.session.status()) if status_due else None
        recording = self.recordings.info() if status_due and self.recordings else None
        holds = (
            f"**Browser holds:** {self.voxels.voxel_count:,} voxels · "
            f"{len(self.map.shown()):,} full-resolution points"
            if status_due
            else None
        )
        for panel in panels:
            panel.sync(params, self.view)
            panel.show_legend(self.style)
            if holds is not None:
                panel.show_holds(holds)
            if status is not None:
                panel.show_status(status)
            if recording is not None:
                panel.show_recording(recording)
            if status_due and panel.timeline is not None:
                panel.timeline.sync()
            if plots is not None:
                panel.show_plots(plots)

    def _apply_view(self) -> None:
        view, old = self.view, self._applied_view
        if view == old:
            return
        self.voxels.set_voxel_size(view.voxel_m)
        section = view.section()
        self.map.set_section(section)
        self.voxels.set_section(section)
        self.map.set_visible(view.show_map)
        self.voxels.set_visible(view.show_map)
        self.robot.visible = view.show_robot
        self.grid.visible = view.show_grid
        self.trajectories["ekf"].set_visible(view.show_ekf)
        self.trajectories["odometry"].set_visible(view.show_odometry)
        self.trajectories["northstar"].set_visible(view.show_northstar)
        self.trajectories["smoothed"].set_visible(view.show_smoothed)
        if "truth" in self.trajectories:
            self.trajectories["truth"].set_visible(view.show_truth)
        self.landmarks.set_visible(view.show_landmarks)
        self._applied_view = view


def smoothed_path(p: Pipeline) -> tuple[np.ndarray, int] | None:
    """The smoother's trajectory (x, y) [m, world frame] at the odometry times the layer
    draws (:func:`web.scene.decimated`), and the smoother's update count (the line's
    version: an update moves the past); None while the smoother is off or has no
    keyframe."""
    s = p.smoother
    if s is None or not s.n_keyframes:
        return None
    t = s.odometry.array[:, 0]
    return s.poses_at(t[decimated(len(t))])[:, :2], s.stats.updates


def truth_until(truth: np.ndarray, t: float) -> np.ndarray:
    """The true poses (x, y) [m] up to time ``t`` [s] of ``truth`` (N, 4: t, x, y, theta,
    sorted by t): the true trajectory as far as the estimate has come."""
    return truth[: int(np.searchsorted(truth[:, 0], t, side="right")), 1:3].copy()


def map_time_span(store: MapStore) -> tuple[float, float]:
    """Times [s] of the map's first and newest point ((0, 0) for an empty map)."""
    if not len(store):
        return 0.0, 0.0
    return store.chunks[0].t_span[0], store.chunks[-1].t_span[1]


def map_style(view: ViewState, t_first: float, t_last: float, lm: LandmarkLayer) -> MapStyle:
    """The colours for ``view``: heights from the floor to the ceiling found (2.8 m before),
    times from the map's first point over :func:`web.colouring.time_span`."""
    ceiling = lm.landmarks.ceiling if lm.landmarks is not None else None
    return MapStyle(
        color_mode=view.color_mode,
        point_size=view.point_size,
        z_max=round(ceiling.height_m, 1) if ceiling is not None else 2.8,
        t0=t_first,
        time_span_s=time_span(t_last - t_first),
    )


def plot_data(p: Pipeline) -> PlotData:
    """The x, y, theta series of odometry, NorthStar and EKF on the EKF's time base.

    Up to :data:`PLOT_POINTS` EKF poses, evenly spread; odometry and NorthStar are
    interpolated to those times (held at their first/last pose outside their own span;
    before the first NorthStar pose its series repeats the EKF's). theta in degrees.
    """
    navigation = navigation_steps(p.navigator)
    ekf = p.trajectory.array
    if len(ekf) < 2:
        zeros = np.zeros(2)
        return PlotData(zeros, {k: (zeros, zeros, zeros) for k in ("x", "y", "theta")}, navigation)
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
    return PlotData(t.copy(), series, navigation)  # type: ignore[arg-type]


def navigation_steps(nav: Navigator) -> tuple[np.ndarray, np.ndarray]:
    """The navigator's state over time as a step series (t [s], code): each logged
    transition at ``t`` gives the points (t, from) and (t, to), and the series ends in
    the current state at the latest event time; codes index :data:`NAV_STATES`."""
    code = {state: k for k, state in enumerate(NAV_STATES)}
    ts: list[float] = []
    ys: list[int] = []
    for tr in nav.transitions:
        ts += [tr.t, tr.t]
        ys += [code[tr.source], code[tr.target]]
    ts.append(max(nav.now, ts[-1]) if ts else nav.now)
    ys.append(code[nav.state])
    if len(ts) == 1:  # uplot needs two points for a line
        ts.insert(0, ts[0])
        ys.insert(0, ys[0])
    return np.asarray(ts, dtype=float), np.asarray(ys, dtype=float)
