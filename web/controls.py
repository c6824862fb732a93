"""One browser's control panel: the GUI folders over the session's public API.

Folders: Session, Drive, Filter, Navigation, Landmarks, SLAM, View, Measure, Sections,
Floor plan (:mod:`web.tools`), Status, Plots. Every
control calls the same :class:`server.app.session.Session` methods as the REST routes
(``start_run``, ``stop_run``, ``reset_estop``, ``drive`` — the dead-man path of
``POST /api/drive`` — and ``update_params``, the parameter model of ``PATCH /api/params``),
and the record toggle the REST routes' recording manager, so neither front end holds logic
of its own. A rejected value or command is shown in the folder's message line
and the control returns to the value in force; nothing raises into viser.

Each browser gets its own panel (viser's per-client GUI), so that controls can be locked
per browser: every control that moves the robot or changes a parameter is registered
through :meth:`ControlPanel._guard`, and :meth:`ControlPanel.set_locked` disables exactly
those. The viewer's update loop keeps every panel showing the same state
(:meth:`ControlPanel.sync`), whichever browser or REST client changed it.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path as FilePath
from typing import Any, Protocol, get_args

import numpy as np
import viser
import viser.uplot
from pydantic import ValidationError

from server.app.auth import OperatorAuthError, TokenGuard
from server.app.session import Session, SessionError
from server.core.navigation import NavState
from server.core.params import FilterParams, LandmarkParams, Params
from server.io.recording import RecordingError
from web.colouring import COLOR_MODES, MapStyle, Section, legend_image
from web.timeline import ReplayControl, TimelineFolder
from web.tools import ToolFolders

#: The failure-throttle client of every browser's token field (:meth:`TokenGuard.try_token`).
VIEWER_CLIENT = "viewer"
#: A control the user touched this recently [s] is not overwritten by :meth:`sync`
#: (its own change may still be on its way through the session).
USER_EDIT_GRACE_S = 0.5
#: The View folder's full-resolution window slider ends here [s].
FULL_RES_MAX_S = 120.0
#: Speeds of one Drive press: the dead-man holds it ``navigation.manual_timeout_s``.
DRIVE_HOLD_HZ = 5.0

EKF_MODES: tuple[str, ...] = get_args(FilterParams.model_fields["mode"].annotation)

Path = tuple[str | int, ...]


@dataclass(frozen=True)
class ParamSlider:
    """A slider bound to one parameter: ``path`` into :class:`Params` (an int indexes a
    tuple field), range and step in the parameter's own unit."""

    folder: str
    label: str
    path: Path
    min: float
    max: float
    step: float
    #: An integer parameter (the value is sent as an int).
    integer: bool = False
    #: "slider", or "number" (a typed value, for a range too wide for a slider).
    widget: str = "slider"


LM = "Landmarks"
SLAM = "SLAM"
PARAM_SLIDERS = (
    ParamSlider("Filter", "Q wheel 1 [(rad/s)²]", ("ekf", "q_wheel", 0), 0.001, 0.5, 0.001),
    ParamSlider("Filter", "Q wheel 2 [(rad/s)²]", ("ekf", "q_wheel", 1), 0.001, 0.5, 0.001),
    ParamSlider("Filter", "Q wheel 3 [(rad/s)²]", ("ekf", "q_wheel", 2), 0.001, 0.5, 0.001),
    ParamSlider("Filter", "R x [m²]", ("ekf", "r_x"), 0.001, 5.0, 0.001),
    ParamSlider("Filter", "R y [m²]", ("ekf", "r_y"), 0.001, 5.0, 0.001),
    ParamSlider("Filter", "R θ [rad²]", ("ekf", "r_theta"), 0.0005, 0.5, 0.0005),
    ParamSlider("Filter", "Heading gate [σ]", ("ekf", "heading_gate"), 0.5, 20.0, 0.5),
    ParamSlider("Navigation", "Cruise speed [m/s]", ("navigation", "cruise_speed"), 0.0, 0.8, 0.01),
    ParamSlider("Navigation", "Turn rate [rad/s]", ("navigation", "turn_rate"), 0.1, math.pi, 0.01),
    ParamSlider(
        "Navigation", "IR threshold [m]", ("navigation", "ir_threshold_m"), 0.04, 0.30, 0.01
    ),
    ParamSlider(LM, "Gate k_pp [m/m]", ("landmarks", "k_pp"), 0.01, 2.0, 0.01),
    ParamSlider(LM, "Gate k_pl [m/m]", ("landmarks", "k_pl"), 0.005, 1.0, 0.005),
    ParamSlider(LM, "Failure limit [points]", ("landmarks", "failure_limit"), 1, 100, 1, True),
    ParamSlider(LM, "Sweep gate k_pp [m/m]", ("landmarks", "k_pp_sweep"), 0.01, 2.0, 0.01),
    ParamSlider(LM, "Grow gap [m]", ("landmarks", "grow_gap_m"), 0.0, 5.0, 0.05),
    ParamSlider(LM, "Grow across [m]", ("landmarks", "grow_occluded_m"), 0.0, 20.0, 0.1),
    ParamSlider(LM, "Corner gate [m]", ("landmarks", "corner_gate_m"), 0.05, 5.0, 0.05),
    ParamSlider(LM, "Corner reach [m]", ("landmarks", "corner_reach_m"), 0.05, 5.0, 0.05),
    ParamSlider(LM, "Corner angle min [deg]", ("landmarks", "corner_angle_min_deg"), 1, 90, 1),
    ParamSlider(
        LM, "Corner wall points [points]", ("landmarks", "corner_min_points"), 2, 500, 1, True
    ),
    ParamSlider(LM, "Corner merge [m]", ("landmarks", "corner_merge_m"), 0.0, 5.0, 0.05),
    ParamSlider(LM, "Min points [points]", ("landmarks", "min_points"), 2, 500, 1, True),
    ParamSlider(LM, "Min length [m]", ("landmarks", "min_length_m"), 0.0, 20.0, 0.1),
    ParamSlider(LM, "Merge angle [deg]", ("landmarks", "merge_angle_deg"), 0.0, 20.0, 0.5),
    ParamSlider(LM, "Merge offset [m]", ("landmarks", "merge_offset_m"), 0.0, 1.0, 0.01),
    ParamSlider(LM, "Merge gap [m]", ("landmarks", "merge_gap_m"), 0.0, 10.0, 0.1),
    ParamSlider(LM, "Fit σ floor [m]", ("landmarks", "point_sigma_m"), 0.001, 1.0, 0.001),
    ParamSlider(
        LM, "Floor clearance [m]", ("landmarks", "wall_floor_clearance_m"), -0.5, 0.5, 0.01
    ),
    ParamSlider(SLAM, "Point σ [m]", ("slam", "point_sigma_m"), 0.001, 1.0, 0.001),
    ParamSlider(SLAM, "Gate χ² [-]", ("slam", "gate_chi2"), 0.5, 100.0, 0.5),
    ParamSlider(SLAM, "Extent margin [m]", ("slam", "extent_margin_m"), 0.0, 20.0, 0.1),
    ParamSlider(SLAM, "Max incidence [deg]", ("slam", "max_incidence_deg"), 0.0, 90.0, 1.0),
    ParamSlider(SLAM, "Init points [points]", ("slam", "init_points"), 3, 1000, 1, True),
    ParamSlider(SLAM, "Init min length [m]", ("slam", "init_min_length_m"), 0.0, 20.0, 0.1),
    ParamSlider(SLAM, "Init max residual [m]", ("slam", "init_max_residual_m"), 0.001, 1.0, 0.001),
    ParamSlider(SLAM, "Re-observe offset [m]", ("slam", "reobserve_offset_m"), 0.0, 10.0, 0.1),
    ParamSlider(SLAM, "Re-observe gap [m]", ("slam", "reobserve_gap_m"), 0.0, 20.0, 0.1),
    ParamSlider(SLAM, "Re-observe angle [deg]", ("slam", "reobserve_angle_deg"), 0.0, 45.0, 0.5),
    ParamSlider(SLAM, "Re-observe after [m]", ("slam", "reobserve_after_m"), 0.0, 100.0, 0.5),
    ParamSlider(
        SLAM, "Heading R scale [-]", ("slam", "heading_r_scale"), 1.0, 1e6, 1.0, widget="number"
    ),
    ParamSlider(SLAM, "Drift σ [rad/m]", ("slam", "drift_std"), 0.0, 1.0, 0.0005),
    ParamSlider(SLAM, "Drift walk [rad/m/√m]", ("slam", "drift_walk"), 0.0, 1.0, 0.0005),
    ParamSlider(SLAM, "Turn scale σ [-]", ("slam", "turn_scale_std"), 0.0, 0.2, 0.001),
    ParamSlider(SLAM, "Distance scale σ [-]", ("slam", "distance_scale_std"), 0.0, 0.2, 0.001),
    *(
        ParamSlider(
            SLAM, f"NorthStar map {name} [-]", ("slam", "northstar_xy_map", i), -2.0, 2.0, 0.001
        )
        for i, name in enumerate(("A00", "A01", "A10", "A11"))
    ),
    ParamSlider(
        SLAM, "NorthStar scale min span [m]", ("slam", "northstar_scale_min_span_m"), 0.0, 20.0, 0.1
    ),
    ParamSlider(
        SLAM, "NorthStar scale jump [m]", ("slam", "northstar_scale_jump_m"), 0.1, 20.0, 0.1
    ),
    ParamSlider(
        SLAM,
        "NorthStar scale var × [-]",
        ("slam", "northstar_scale_var_scale"),
        1.0,
        1e6,
        1.0,
        widget="number",
    ),
    ParamSlider(SLAM, "Q scale [-]", ("slam", "q_scale"), 0.01, 10.0, 0.01),
    ParamSlider(SLAM, "Max walls [walls]", ("slam", "max_walls"), 1, 5000, 1, True),
)
EXTRACTORS: tuple[str, ...] = get_args(LandmarkParams.model_fields["extractor"].annotation)


def param_value(params: Params, path: Path) -> Any:
    """The value at ``path`` in ``params``."""
    value: Any = params
    for key in path:
        value = value[key] if isinstance(key, int) else getattr(value, key)
    return value


def param_change(params: Params, path: Path, value: Any) -> dict[str, Any]:
    """The nested partial update (as for ``PATCH /api/params``) setting ``path`` to
    ``value``; a tuple element is sent as the whole tuple with that element replaced."""
    if isinstance(path[-1], int):
        items = list(param_value(params, path[:-1]))
        items[path[-1]] = value
        return param_change(params, path[:-1], items)
    change: dict[str, Any] = {path[-1]: value}  # type: ignore[dict-item]
    for key in reversed(path[:-1]):
        change = {key: change}  # type: ignore[dict-item]
    return change


@dataclass(frozen=True)
class ViewState:
    """What every browser shows (shared: the scene is one)."""

    color_mode: str = "height"
    point_size: float = 0.03
    show_map: bool = True
    show_robot: bool = True
    show_grid: bool = True
    show_ekf: bool = True
    show_odometry: bool = True
    show_northstar: bool = True
    #: The smoother's trajectory (while the smoother runs).
    show_smoothed: bool = True
    #: The simulator's true trajectory (a replayed simulated recording only).
    show_truth: bool = True
    show_landmarks: bool = True
    #: Level of detail: the voxel map's voxel size [m] and how many seconds of the newest
    #: points are also shown at full resolution (0: none).
    voxel_m: float = 0.05
    full_res_s: float = 10.0
    #: Sections: a height band [m] and a clip box [m] (world frame), each switched on.
    band_on: bool = False
    band_min: float = 0.9
    band_max: float = 1.1
    box_on: bool = False
    box_x_min: float = -5.0
    box_x_max: float = 25.0
    box_y_min: float = -5.0
    box_y_max: float = 5.0

    def section(self) -> Section:
        """The points kept (:class:`web.colouring.Section`)."""
        inf = math.inf
        z = (self.band_min, self.band_max) if self.band_on else (-inf, inf)
        box = (
            (self.box_x_min, self.box_x_max, self.box_y_min, self.box_y_max)
            if self.box_on
            else (-inf, inf, -inf, inf)
        )
        return Section(z[0], z[1], *box)


class Recordings(Protocol):
    """The recording manager the REST routes use (:class:`server.app.recordings.
    RecordingManager`): one recording at a time on the session."""

    def start(self, name: str | None = None) -> dict[str, Any]:
        """Start recording (to ``name`` in the recordings folder); its ``info()``."""

    def stop(self) -> dict[str, Any]:
        """Stop recording; what was written (``name``, ``bytes``, counts)."""

    def info(self) -> dict[str, Any]:
        """The recording in progress: ``recording``, ``name``, ``path``, ``events``."""


class ViewerHost(Protocol):
    """What a panel needs of the viewer that owns it (:class:`web.viewer.Viewer`)."""

    session: Session
    guard: TokenGuard | None
    view: ViewState
    recordings: Recordings | None
    #: A replay to drive from the Replay folder, and its time span [s].
    replay: ReplayControl | None
    replay_span: tuple[float, float]
    #: The true trajectory of a simulated recording (N, 4), empty when there is none.
    truth: np.ndarray

    def set_view(self, view: ViewState) -> None:
        """Apply new view settings to every browser."""

    def export_map(self) -> FilePath:
        """Write the current map to a file and return its path."""

    def shown_points(self) -> np.ndarray:
        """The map points the browsers show now (N, 3) [m]."""

    def ceiling_m(self) -> float | None:
        """The ceiling height found [m], None before there is one."""

    def map_extent(self) -> tuple[float, float, float, float] | None:
        """(x_min, x_max, y_min, y_max) of the map [m], None while it is empty."""

    def robot_pose(self) -> tuple[float, float, float]:
        """The robot's pose (x [m], y [m], theta [rad])."""


@dataclass(frozen=True)
class PlotData:
    """Time [s] and, per axis (x [m], y [m], theta [deg]), the odometry, NorthStar and EKF
    series on that time base; and the navigator's state as a step series: event times [s]
    and the state's code (its index in :data:`NAV_STATES`)."""

    t: np.ndarray
    series: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]
    navigation: tuple[np.ndarray, np.ndarray]


#: The navigator plot's codes: state ``NAV_STATES[k]`` is drawn at height k.
NAV_STATES = tuple(NavState)
NAV_PLOT_TITLE = "Navigator state: " + ", ".join(f"{k} {s.value}" for k, s in enumerate(NAV_STATES))
NAV_PLOT_CONFIG = (
    {"label": "t [s]"},
    {"label": "state", "stroke": "#9467bd", "width": 1.5},
)


PLOT_AXES = (("x", "x [m]"), ("y", "y [m]"), ("theta", "θ [deg]"))
PLOT_SERIES = (("odometry", "#1f77b4"), ("NorthStar", "#2ca02c"), ("EKF", "#d62728"))
PLOT_SERIES_CONFIG = (
    {"label": "t [s]"},
    *({"label": name, "stroke": rgb, "width": 1.5} for name, rgb in PLOT_SERIES),
)


class ControlPanel:
    """The GUI of one connected browser (see the module docstring)."""

    def __init__(self, client: viser.ClientHandle, viewer: ViewerHost) -> None:
        self.client = client
        self.viewer = viewer
        self.session: Session = viewer.session
        self.guarded: list[Any] = []
        self.locked = False
        gui = client.gui
        self._param_handles: list[tuple[ParamSlider, viser.GuiSliderHandle]] = []
        self._view_handles: dict[str, Any] = {}
        self._status_text = ""
        # viser runs callbacks in a thread pool: one slider drag gives several at once.
        # Each applies the control's value *as it is when it gets this lock*, so the
        # last one to run applies the latest value, whatever order they ran in.
        self._apply_lock = threading.Lock()

        guard = viewer.guard
        if guard is not None and guard.required:
            with gui.add_folder("Operator"):
                token = gui.add_text("Operator token", initial_value="")
                unlock = gui.add_button("Unlock controls", icon=viser.Icon.LOCK_OPEN)
                self.operator_message = gui.add_markdown(
                    "Watching only: enter the operator token to drive and tune."
                )
                unlock.on_click(lambda _: self._unlock(token))
        self.timeline = (
            TimelineFolder(gui, viewer.replay, viewer.session, viewer.replay_span)
            if viewer.replay is not None
            else None
        )
        with gui.add_folder("Session"):
            self._session_buttons(gui)
            self.session_message = gui.add_markdown("")
        with gui.add_folder("Drive"):
            self._drive_buttons(gui)
            self.drive_message = gui.add_markdown("")
        self.messages: dict[str, Any] = {}
        with gui.add_folder("Filter"):
            self.mode_dropdown = self._guard(
                gui.add_dropdown("EKF mode", EKF_MODES, initial_value=self.session.params.ekf.mode)
            )
            self.mode_dropdown.on_update(self._on_mode)
            self._param_sliders(gui, "Filter")
            self.filter_message = self.messages["Filter"] = gui.add_markdown("")
        with gui.add_folder("Navigation"):
            self._param_sliders(gui, "Navigation")
            self.navigation_message = self.messages["Navigation"] = gui.add_markdown("")
        with gui.add_folder(LM):
            self._view_handles["show_landmarks"] = gui.add_checkbox(
                "Show walls and corners", self.viewer.view.show_landmarks
            )
            self.extractor_dropdown = self._guard(
                gui.add_dropdown(
                    "Extractor",
                    EXTRACTORS,
                    initial_value=self.session.params.landmarks.extractor,
                )
            )
            self.extractor_dropdown.on_update(self._on_extractor)
            self._param_sliders(gui, LM)
            self.messages[LM] = gui.add_markdown("")
        with gui.add_folder(SLAM, expand_by_default=False):
            self._param_sliders(gui, SLAM)
            self.messages[SLAM] = gui.add_markdown("")
        with gui.add_folder("View"):
            self._view_controls(gui)
        self.tools = ToolFolders(client, gui, viewer)
        for key, handle in self.tools.view_handles.items():
            self._view_handles[key] = handle
            handle.on_update(self._view_callback(key, handle))
        with gui.add_folder("Status"):
            self.status_markdown = gui.add_markdown("connecting…")
        with gui.add_folder("Plots", expand_by_default=False):
            self.plots = {
                key: gui.add_uplot(
                    (np.zeros(2),) * 4,
                    PLOT_SERIES_CONFIG,
                    title=title,
                    scales={"x": {"time": False}},
                    aspect=1.6,
                )
                for key, title in PLOT_AXES
            }
            self.navigation_plot = gui.add_uplot(
                (np.zeros(2),) * 2,
                NAV_PLOT_CONFIG,
                title=NAV_PLOT_TITLE,
                scales={"x": {"time": False}, "y": {"range": [0, len(NAV_STATES) - 1]}},
                aspect=1.6,
            )

    # -- the one place where robot-moving and parameter-changing controls are registered --
    def _guard(self, handle: Any) -> Any:
        """Register a control that moves the robot or changes a parameter."""
        self.guarded.append(handle)
        return handle

    def set_locked(self, locked: bool) -> None:
        """Disable (or enable) every guarded control in this browser only; while locked,
        their callbacks also refuse (a disabled control is only a hint to the page)."""
        self.locked = locked
        for handle in self.guarded:
            handle.disabled = locked

    def _unlock(self, token: Any) -> None:
        """Check the typed token (constant time) and unlock this browser's controls."""
        guard = self.viewer.guard
        try:
            # every browser's attempts count together: a browser can reconnect at will
            ok = guard is not None and guard.try_token(VIEWER_CLIENT, token.value)
        except OperatorAuthError as exc:
            token.value = ""
            self.operator_message.content = f"**Locked**: {exc.message}."
            return
        token.value = ""
        self.set_locked(not ok)
        self.operator_message.content = (
            "Controls unlocked in this browser." if ok else "**Wrong token**: still locked."
        )

    # -- Session ------------------------------------------------------------------------
    def _session_buttons(self, gui: viser.GuiApi) -> None:
        # Stop is never locked: anyone watching may stop the robot.
        actions: list[tuple[str, Callable[[], Any], str, bool]] = [
            ("Start autonomous", lambda: self.session.start_run("autonomous"), "ROBOT", True),
            ("Start manual", lambda: self.session.start_run("manual"), "STEERING_WHEEL", True),
            ("Stop", self.session.stop_run, "PLAYER_STOP", False),
            ("Reset e-stop", self.session.reset_estop, "REFRESH", True),
        ]
        for label, action, icon, guarded in actions:
            button = gui.add_button(label, icon=getattr(viser.Icon, icon))
            if guarded:
                self._guard(button)
            button.on_click(self._command(action, lambda: self.session_message, label, guarded))
        export = gui.add_button("Export map (PLY)", icon=viser.Icon.DOWNLOAD)
        export.on_click(lambda _: self._export())
        self.record_button = None
        if self.viewer.recordings is not None:
            self.record_name = self._guard(
                gui.add_text("Recording name", initial_value="", hint="empty: date and time")
            )
            self.record_button = self._guard(
                gui.add_button("Start recording", icon=viser.Icon.PLAYER_RECORD)
            )
            self.record_button.on_click(lambda _: self._toggle_recording())
            self.record_markdown = gui.add_markdown("**Recording:** off")
            self._recording_text = ""

    def _toggle_recording(self) -> None:
        """Start a recording, or stop the one in progress (whoever started it)."""
        recordings = self.viewer.recordings
        if self.locked or recordings is None:
            return
        try:
            if recordings.info()["recording"]:
                done = recordings.stop()
                self.session_message.content = (
                    f"Recorded `{done['name']}`: {format_bytes(done['bytes'])}, "
                    f"{done['events']:,} events"
                )
            else:
                name = self.record_name.value.strip() or None
                recordings.start(name)
                self.session_message.content = ""
        except (RecordingError, ValueError, OSError) as exc:
            self.session_message.content = f"**Recording:** {exc}"
        self.show_recording(recordings.info())

    def show_recording(self, info: dict[str, Any]) -> None:
        """Show the recording in progress (name, size on disk, events) and the toggle's
        label; sent only when it changed."""
        if self.record_button is None:
            return
        if info.get("recording"):
            path = FilePath(info["path"])
            size = path.stat().st_size if path.exists() else 0
            text = (
                f"**Recording:** `{info['name']}` · {format_bytes(size)} · "
                f"{info['events']:,} events"
            )
            label = "Stop recording"
        else:
            text, label = "**Recording:** off", "Start recording"
        if text != self._recording_text:
            self._recording_text = text
            self.record_markdown.content = text
        if self.record_button.label != label:
            self.record_button.label = label

    def _command(
        self, action: Callable[[], Any], message: Callable[[], Any], label: str, guarded: bool
    ) -> Callable[[Any], None]:
        def run(_: Any) -> None:
            if guarded and self.locked:
                return
            try:
                action()
            except SessionError as exc:
                message().content = f"**{label}:** {exc}"
            else:
                message().content = ""

        return run

    def _export(self) -> None:
        try:
            path = self.viewer.export_map()
        except OSError as exc:
            self.session_message.content = f"**Export failed:** {exc}"
        else:
            self.session_message.content = f"Map written to `{path}`"

    # -- Drive --------------------------------------------------------------------------
    def _drive_buttons(self, gui: viser.GuiApi) -> None:
        self.drive_speed = self._guard(
            gui.add_slider("Speed [m/s]", 0.05, 0.8, 0.05, 0.2, hint="each press: 0.5 s")
        )
        moves = (
            ("Forward", "ARROW_UP", (1.0, 0.0, 0.0)),
            ("Back", "ARROW_DOWN", (-1.0, 0.0, 0.0)),
            ("Left", "ARROW_LEFT", (0.0, 1.0, 0.0)),
            ("Right", "ARROW_RIGHT", (0.0, -1.0, 0.0)),
            ("Rotate left", "ROTATE", (0.0, 0.0, 1.0)),
            ("Rotate right", "ROTATE_CLOCKWISE", (0.0, 0.0, -1.0)),
        )
        for label, icon, direction in moves:
            button = self._guard(gui.add_button(label, icon=getattr(viser.Icon, icon)))
            button.on_hold(self._drive_callback(direction), callback_hz=DRIVE_HOLD_HZ)

    def _drive_callback(self, direction: tuple[float, float, float]) -> Callable[[Any], None]:
        def drive(_: Any) -> None:
            if not self.locked:
                self.drive(*direction)

        return drive

    def drive(self, fx: float, fy: float, fomega: float) -> tuple[float, float, float] | None:
        """One Drive press: (fx, fy) times the speed slider [m/s], fomega times the speed
        over the wheel distance rb [rad/s] (the wheels' rim speed equals the slider's)."""
        speed = float(self.drive_speed.value)
        omega = fomega * speed / self.session.params.robot.layout().rb
        try:
            sent = self.session.drive(fx * speed, fy * speed, omega)
        except SessionError as exc:
            self.drive_message.content = f"**Drive:** {exc}"
            return None
        self.drive_message.content = ""
        return sent

    # -- Filter and Navigation ------------------------------------------------------------
    def _param_sliders(self, gui: viser.GuiApi, folder: str) -> None:
        params = self.session.params
        for spec in PARAM_SLIDERS:
            if spec.folder != folder:
                continue
            value = param_value(params, spec.path)
            if spec.widget == "number":
                control = gui.add_number(
                    spec.label, value, min=spec.min, max=spec.max, step=spec.step
                )
            else:
                control = gui.add_slider(spec.label, spec.min, spec.max, spec.step, value)
            handle = self._guard(control)
            handle.on_update(self._slider_callback(spec, handle))
            self._param_handles.append((spec, handle))

    def _slider_callback(self, spec: ParamSlider, handle: Any) -> Callable[[Any], None]:
        def update(event: viser.GuiEvent) -> None:
            if event.client is None:  # set by sync(), not by a person
                return
            if self.locked:  # a locked browser changes nothing; show the value in force
                self.sync(self.session.params, self.viewer.view, force=True)
                return
            with self._apply_lock:
                value = round(handle.value) if spec.integer else float(handle.value)
                change = param_change(self.session.params, spec.path, value)
                self.apply_params(change, spec.folder)

        return update

    def _on_mode(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        if self.locked:
            self.sync(self.session.params, self.viewer.view, force=True)
        else:
            with self._apply_lock:
                self.apply_params({"ekf": {"mode": self.mode_dropdown.value}}, "Filter")

    def _on_extractor(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        if self.locked:
            self.sync(self.session.params, self.viewer.view, force=True)
        else:
            with self._apply_lock:
                change = {"landmarks": {"extractor": self.extractor_dropdown.value}}
                self.apply_params(change, LM)

    def apply_params(self, changes: dict[str, Any], folder: str = "Filter") -> str:
        """Apply a partial parameter update; return (and show) the error, "" if applied.

        A rejected update changes nothing and the controls return to the values in force.
        """
        message = self.messages[folder]
        try:
            self.session.update_params(changes)
        except ValidationError as exc:
            error = "; ".join(
                f"{'.'.join(str(p) for p in e['loc']) or 'value'}: {e['msg']}" for e in exc.errors()
            )
        except SessionError as exc:
            error = str(exc)
        else:
            message.content = ""
            return ""
        message.content = f"**Not applied:** {error}"
        self.sync(self.session.params, self.viewer.view, force=True)
        return error

    # -- View -----------------------------------------------------------------------------
    def _view_controls(self, gui: viser.GuiApi) -> None:
        view = self.viewer.view
        h = self._view_handles
        h["color_mode"] = gui.add_dropdown("Colour", COLOR_MODES, initial_value=view.color_mode)
        self.legend_image = gui.add_image(legend_image(), label="Colour scale", format="png")
        self.legend_markdown = gui.add_markdown("")
        self._legend: tuple[str, str, str] | None = None
        h["point_size"] = gui.add_slider("Point size [m]", 0.005, 0.1, 0.005, view.point_size)
        h["voxel_m"] = gui.add_slider("Voxel size [m]", 0.01, 0.5, 0.01, view.voxel_m)
        # a view set in code may keep more (math.inf: every point); the slider then sits at
        # its end until someone moves it
        h["full_res_s"] = gui.add_slider(
            "Full resolution: last [s]",
            0.0,
            FULL_RES_MAX_S,
            1.0,
            min(view.full_res_s, FULL_RES_MAX_S),
            hint="0: voxels only",
        )
        self.holds_markdown = gui.add_markdown("")
        self._holds = ""
        for key, label in (
            ("show_map", "Map"),
            ("show_robot", "Robot"),
            ("show_grid", "Floor grid"),
            ("show_ekf", "Trajectory: EKF"),
            ("show_odometry", "Trajectory: odometry"),
            ("show_northstar", "Trajectory: NorthStar"),
            ("show_smoothed", "Trajectory: smoothed"),
            *((("show_truth", "Trajectory: truth"),) if len(self.viewer.truth) else ()),
        ):
            h[key] = gui.add_checkbox(label, getattr(view, key))
        for key, handle in h.items():
            handle.on_update(self._view_callback(key, handle))

    def _view_callback(self, key: str, handle: Any) -> Callable[[Any], None]:
        def update(event: viser.GuiEvent) -> None:
            if event.client is not None:
                self.viewer.set_view(replace(self.viewer.view, **{key: handle.value}))

        return update

    # -- kept in step by the viewer's update loop -----------------------------------------
    def sync(self, params: Params, view: ViewState, force: bool = False) -> None:
        """Show ``params`` and ``view`` (skipping controls this browser is editing)."""
        now = time.time()

        def show(handle: Any, value: Any) -> None:
            # update_timestamp moves when the browser's change arrives (before viser runs
            # the callbacks) and when sync() sets it: either way, leave it be a moment.
            recent = now - handle.update_timestamp < USER_EDIT_GRACE_S
            if force or not recent:
                handle.value = value

        for spec, handle in self._param_handles:
            show(handle, param_value(params, spec.path))
        show(self.mode_dropdown, params.ekf.mode)
        show(self.extractor_dropdown, params.landmarks.extractor)
        for key, handle in self._view_handles.items():
            show(handle, getattr(view, key))

    def show_legend(self, style: MapStyle) -> None:
        """Show the colour scale of ``style`` (sent only when it changed)."""
        legend = style.legend()
        if legend == self._legend:
            return
        self._legend = legend
        name, lo, hi = legend
        self.legend_image.visible = style.color_mode != "single"
        self.legend_markdown.content = f"**{name}:** {lo} (blue) → {hi} (red)" if lo else ""

    def show_holds(self, text: str) -> None:
        """What the browser holds (voxels, full-resolution points)."""
        if text != self._holds:
            self._holds = text
            self.holds_markdown.content = text

    def show_status(self, text: str) -> None:
        """Replace the Status folder's text (sent only when it changed)."""
        if text != self._status_text:
            self._status_text = text
            self.status_markdown.content = text

    def show_plots(self, data: PlotData) -> None:
        """Redraw the x, y, theta and navigator plots."""
        for key, handle in self.plots.items():
            odo, ns, ekf = data.series[key]
            handle.data = (data.t, odo, ns, ekf)
        self.navigation_plot.data = data.navigation


def format_bytes(n: int) -> str:
    """``n`` bytes as B, kB or MB (decimal units)."""
    if n < 1000:
        return f"{n} B"
    if n < 1_000_000:
        return f"{n / 1000:.1f} kB"
    return f"{n / 1_000_000:.2f} MB"


def status_text(status: dict[str, Any]) -> str:
    """The Status folder's Markdown for a ``GET /api/status`` document."""
    pose = status["pose"]
    mode = f" ({status['mode']})" if status.get("mode") else ""
    battery = status.get("battery_v")
    ir = status.get("ir_m")
    rates = status.get("rates_hz") or {}
    counts = status["counts"]
    lines = [
        f"**State:** {status['state']}{mode} · navigator {status.get('navigator', '?')}",
        f"**Pose:** x {pose['x']:.3f} m · y {pose['y']:.3f} m · "
        f"θ {math.degrees(pose['theta']):.1f}°",
        f"**Battery:** {f'{battery:.1f} V' if battery is not None else 'not reported'}",
        "**IR [m]:** " + (" ".join(f"{d:.2f}" for d in ir) if ir else "no reading yet"),
        "**Rates [Hz]:** "
        + (" · ".join(f"{k.removesuffix('Reading')} {v:.1f}" for k, v in rates.items()) or "—"),
        f"**Map:** {counts['scans']} scans · {counts['points']:,} points",
        f"**Landmarks:** {counts.get('walls', 0)} walls · {counts.get('corners', 0)} corners",
    ]
    nav = status.get("navigation")
    if nav:
        lines.append(
            f"**Navigation:** {nav['state']}{' · done: back at the start' if nav['done'] else ''}"
            f" · {nav['distance_m']:.1f} m driven"
        )
        lines += [
            f"↳ {tr['t']:.1f} s {tr['from']} → {tr['to']} ({tr['reason']})"
            for tr in nav["transitions"][-4:]
        ]
    sm = status.get("smoother")
    if sm:
        refused = (
            f" · {sm['failed_updates']} updates refused ({sm['dropped_factors']} factors "
            f"dropped): {sm['last_failure']}"
            if sm["failed_updates"]
            else ""
        )
        if sm.get("factorization") == "QR":
            refused += " · QR factorization (Cholesky refused a rebuild)"
        lines.append(
            f"**Smoother:** {sm['keyframes']} keyframes · {sm['loop_closures']} loop "
            f"closures · {sm['edges']} edges ({sm['edges_seen_again']} seen again){refused}"
        )
    retune = retune_text(status.get("retune"))
    if retune:
        lines.append(retune)
    if status.get("fault"):
        lines.append(f"**Fault:** {status['fault']}")
    for name, dev in (status.get("devices") or {}).items():
        lines.append(f"**{name}:** {'ok' if dev['ok'] else 'FAULT'} — {dev['detail']}")
    return "  \n".join(lines)


def retune_text(retune: dict[str, Any] | None) -> str:
    """The Status line of the whole-history re-tune (``GET /api/status`` ``retune``); empty
    before the first."""
    if not retune or retune["state"] == "idle":
        return ""
    state = retune["state"]
    what = f"{retune['events']:,} events in {retune['seconds']:.1f} s"
    if state == "running":
        text = f"running {100 * retune['progress']:.0f} % ({what})"
    elif state == "done":
        text = f"done, map and trajectory swapped in ({what})"
    elif state == "failed":
        text = f"failed: {retune['error']}"
    else:
        text = state
    return f"**Re-tune:** {text}"
