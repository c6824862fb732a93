"""The viewer's 3D layers: the chunked point cloud and the trajectories.

Scene tree (world frame, z up, metres)::

    /map/chunk_0000 ...   fixed-size point cloud nodes (float32 positions)
    /trajectories/ekf     line segments of each trajectory, drawn just above the floor
    /trajectories/odometry
    /trajectories/northstar

Every node is added to the *server's* scene, so viser keeps its latest state and a browser
that connects late receives every chunk. :class:`MapLayer` cuts the map's chunks into nodes
of at most ``node_points`` points and re-sends a node only when it grew (only the chunk
being filled is ever written to, so a steady run sends one node per update).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import viser

from server.core.mapping.mapstore import MapStore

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
    """The point cloud as fixed-size scene nodes (see the module docstring).

    Each map chunk of capacity C is shown as ``n = ceil(C / node_points)`` nodes of
    ``ceil(C / n)`` points (50,000-point chunks: five nodes of 10,000), node
    ``i * n + k`` holding points ``[k L, (k + 1) L)`` of chunk ``i``. A node is re-sent
    when its filled length changed (the map is append-only, so that is exactly when the
    chunk's ``version`` moved past its slice), which bounds one update to ``L`` points.
    """

    def __init__(
        self, scene: viser.SceneApi, style: MapStyle = MapStyle(), node_points: int = 10_000
    ) -> None:
        if node_points <= 0:
            raise ValueError(f"node_points must be > 0, got {node_points}")
        self._scene = scene
        self.style = style
        self.visible = True
        self.node_points = node_points
        self._handles: dict[int, viser.PointCloudHandle] = {}
        self._sent: dict[int, int] = {}  # node -> points sent

    @property
    def names(self) -> list[str]:
        """The chunk nodes in the scene, in order."""
        return [self._handles[i].name for i in sorted(self._handles)]

    def layout(self, chunk_size: int) -> tuple[int, int]:
        """(nodes per map chunk, points per node) for chunks of ``chunk_size``."""
        per_chunk = -(-chunk_size // self.node_points)
        return per_chunk, -(-chunk_size // per_chunk)

    def snapshot(self, store: MapStore) -> list[tuple[int, np.ndarray]]:
        """Copies (node, xyz) of the nodes whose filled length changed since they were
        last sent. Call with the pipeline held still (it only copies)."""
        per_chunk, length = self.layout(store.chunk_size)
        out = []
        for i, chunk in enumerate(store.chunks):
            for k in range(per_chunk):
                filled = min(max(chunk.size - k * length, 0), length)
                node = i * per_chunk + k
                if filled and self._sent.get(node) != filled:
                    xyz = chunk.data["xyz"][k * length : k * length + filled].copy()
                    out.append((node, xyz))
        return out

    def apply(self, changed: list[tuple[int, np.ndarray]]) -> None:
        """Send the changed nodes (outside the pipeline's lock)."""
        for node, xyz in changed:
            colors = self.style.colors(xyz)
            handle = self._handles.get(node)
            if handle is not None:
                handle.points = xyz
                handle.colors = colors
            else:
                self._handles[node] = self._scene.add_point_cloud(
                    chunk_name(node),
                    xyz,
                    colors,
                    point_size=self.style.point_size,
                    point_shape="square",
                    precision="float32",
                    point_shading="flat",
                    visible=self.visible,
                )
            self._sent[node] = len(xyz)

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
        for handle in self._handles.values():
            handle.point_size = style.point_size
        if recolor:
            self._sent.clear()

    def set_visible(self, visible: bool) -> None:
        """Show or hide every chunk."""
        self.visible = visible
        for handle in self._handles.values():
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
