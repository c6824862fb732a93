"""The viewer's 3D layers: the chunked point cloud and the trajectories.

Scene tree (world frame, z up, metres)::

    /map/chunk_0000 ...   one point cloud per map chunk (float32 positions)
    /trajectories/ekf     line segments of each trajectory, drawn just above the floor
    /trajectories/odometry
    /trajectories/northstar

Every node is added to the *server's* scene, so viser keeps its latest state and a browser
that connects late receives every chunk. :class:`MapLayer` mirrors the map's chunks one to
one and re-sends a chunk only when its ``version`` changed (only the chunk being filled is
ever written to, so a steady run sends one chunk per update).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import viser

from server.mapstore import MapStore

#: Colour stops of the height colour map (blue, cyan, green, yellow, red), low to high.
HEIGHT_STOPS = np.array(
    [[48, 18, 160], [30, 160, 230], [50, 200, 80], [240, 220, 40], [220, 40, 30]], dtype=float
)
#: Trajectories are drawn this high [m] above the floor so the grid does not hide them.
TRAJECTORY_Z_M = 0.01
#: At most this many segments per trajectory are sent (longer ones are decimated).
MAX_SEGMENTS = 4000


def height_colors(z: np.ndarray, z_min: float, z_max: float) -> np.ndarray:
    """RGB uint8 (N, 3) for heights ``z`` [m]: ``z_min`` blue through ``z_max`` red (clipped).

    The fraction f = (z - z_min) / (z_max - z_min) is interpolated linearly between the
    equally spaced :data:`HEIGHT_STOPS`.
    """
    span = z_max - z_min if z_max > z_min else 1.0
    f = np.clip((np.asarray(z, dtype=float) - z_min) / span, 0.0, 1.0)
    xs = np.linspace(0.0, 1.0, len(HEIGHT_STOPS))
    rgb = np.column_stack([np.interp(f, xs, HEIGHT_STOPS[:, c]) for c in range(3)])
    return rgb.astype(np.uint8)


@dataclass(frozen=True)
class MapStyle:
    """How the map is drawn: ``color_mode`` "height" or "single", sizes in metres."""

    color_mode: str = "height"
    single_rgb: tuple[int, int, int] = (230, 230, 230)
    z_min: float = 0.0
    z_max: float = 2.8
    point_size: float = 0.02

    def colors(self, xyz: np.ndarray) -> np.ndarray:
        """Per-point colours (N, 3) uint8."""
        if self.color_mode == "height":
            return height_colors(xyz[:, 2], self.z_min, self.z_max)
        return np.tile(np.array(self.single_rgb, dtype=np.uint8), (len(xyz), 1))


def chunk_name(index: int) -> str:
    """The scene name of map chunk ``index``."""
    return f"/map/chunk_{index:04d}"


class MapLayer:
    """The point cloud, one scene node per map chunk (see the module docstring)."""

    def __init__(self, scene: viser.SceneApi, style: MapStyle = MapStyle()) -> None:
        self._scene = scene
        self.style = style
        self.visible = True
        self._handles: list[viser.PointCloudHandle] = []
        self._versions: list[int] = []
        #: Names of the chunks re-sent by the last :meth:`snapshot`/:meth:`apply` pair.
        self.last_sent: list[str] = []

    @property
    def names(self) -> list[str]:
        """The chunk nodes in the scene."""
        return [h.name for h in self._handles]

    def snapshot(self, store: MapStore) -> list[tuple[int, int, np.ndarray]]:
        """Copies of the chunks that changed since they were last sent: (index, version,
        xyz). Call with the pipeline held still (it only copies)."""
        out = []
        for i, chunk in enumerate(store.chunks):
            if i >= len(self._versions) or self._versions[i] != chunk.version:
                out.append((i, chunk.version, chunk.view("xyz").copy()))
        return out

    def apply(self, changed: list[tuple[int, int, np.ndarray]]) -> None:
        """Send the changed chunks (outside the pipeline's lock)."""
        self.last_sent = []
        for i, version, xyz in changed:
            colors = self.style.colors(xyz)
            if i < len(self._handles):
                handle = self._handles[i]
                handle.points = xyz
                handle.colors = colors
                self._versions[i] = version
            else:
                handle = self._scene.add_point_cloud(
                    chunk_name(i),
                    xyz,
                    colors,
                    point_size=self.style.point_size,
                    point_shape="square",
                    precision="float32",
                    point_shading="flat",
                    visible=self.visible,
                )
                self._handles.append(handle)
                self._versions.append(version)
            self.last_sent.append(handle.name)

    def restyle(self, style: MapStyle) -> None:
        """Change colours or point size; recolouring marks every chunk for re-sending."""
        if style == self.style:
            return
        recolor = (style.color_mode, style.single_rgb, style.z_min, style.z_max) != (
            self.style.color_mode,
            self.style.single_rgb,
            self.style.z_min,
            self.style.z_max,
        )
        self.style = style
        for handle in self._handles:
            handle.point_size = style.point_size
        if recolor:
            self._versions = [-1] * len(self._versions)

    def set_visible(self, visible: bool) -> None:
        """Show or hide every chunk."""
        self.visible = visible
        for handle in self._handles:
            handle.visible = visible


def trajectory_segments(poses: np.ndarray, z: float = TRAJECTORY_Z_M) -> np.ndarray:
    """Line segments (N-1, 2, 3) float32 joining consecutive poses (N, >=2: x, y, ...),
    decimated to at most :data:`MAX_SEGMENTS`; the last pose is always kept."""
    n = len(poses)
    if n > MAX_SEGMENTS + 1:
        idx = np.unique(np.append(np.linspace(0, n - 1, MAX_SEGMENTS + 1).astype(int), n - 1))
        poses = poses[idx]
    pts = np.column_stack([poses[:, 0], poses[:, 1], np.full(len(poses), z)]).astype(np.float32)
    return np.stack([pts[:-1], pts[1:]], axis=1)


class TrajectoryLayer:
    """One trajectory as line segments, created once it has two poses."""

    def __init__(self, scene: viser.SceneApi, name: str, rgb: tuple[int, int, int]) -> None:
        self._scene = scene
        self.name = name
        self.rgb = rgb
        self.visible = True
        self.handle: viser.LineSegmentsHandle | None = None
        self._length = 0

    def update(self, poses: np.ndarray) -> None:
        """Redraw if the trajectory (N, >=2: x, y, ...) grew."""
        if len(poses) < 2 or len(poses) == self._length:
            return
        self._length = len(poses)
        segments = trajectory_segments(poses)
        if self.handle is None:
            self.handle = self._scene.add_line_segments(
                self.name,
                segments,
                np.array(self.rgb, dtype=np.uint8),
                thickness=2.0,
                thickness_units="screen",
                visible=self.visible,
            )
        else:
            self.handle.points = segments

    def set_visible(self, visible: bool) -> None:
        """Show or hide the trajectory."""
        self.visible = visible
        if self.handle is not None:
            self.handle.visible = visible
