"""The viewer's 3D layers: the recent points at full resolution and the trajectories.

Scene tree (world frame, z up, metres)::

    /map/chunk_0000 ...   fixed-size point cloud nodes (float32 positions) of the most
                          recent points (older ones: the voxel tiles, web.voxel_layer)
    /trajectories/ekf     line segments of each trajectory, drawn just above the floor
    /trajectories/odometry
    /trajectories/northstar
    /trajectories/smoothed  (while the smoother runs)

Every node is added to the *server's* scene, so viser keeps its latest state and a browser
that connects late receives every chunk. :class:`MapLayer` cuts the map's chunks into nodes
of at most ``node_points`` points and re-sends a node only when it grew or its chunk was
re-projected (the map follows the smoother: a loop closure re-sends the chunks it moved,
nothing else; a steady run sends one node per update).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import viser

from server.core.mapping.mapstore import MapStore
from server.core.mapping.trajectory import PoseStdLog
from web.colouring import MapStyle, Section

#: Trajectories are drawn this high [m] above the floor so the grid does not hide them.
TRAJECTORY_Z_M = 0.01
#: At most this many segments per trajectory are sent (longer ones are decimated).
MAX_SEGMENTS = 4000


def chunk_name(index: int) -> str:
    """The scene name of map chunk ``index``."""
    return f"/map/chunk_{index:04d}"


@dataclass(frozen=True)
class NodeUpdate:
    """A node's points to send: ``filled`` of its chunk slice as of its chunk's
    ``projections`` re-projections, their xyz, t and range."""

    node: int
    filled: int
    projections: int
    xyz: np.ndarray
    t: np.ndarray
    rng: np.ndarray


class MapLayer:
    """The most recent points at full resolution, as fixed-size scene nodes (see the module
    docstring).

    Each map chunk of capacity C is shown as ``n = ceil(C / node_points)`` nodes of
    ``ceil(C / n)`` points (50,000-point chunks: five nodes of 10,000), node
    ``i * n + k`` holding points ``[k L, (k + 1) L)`` of chunk ``i``. A node is re-sent
    when its filled length changed or its chunk was re-projected (``Chunk.projections``),
    which bounds an update without re-projection to ``L`` points. A node whose newest point
    (to the scan: :meth:`Chunk.last_time`) is older than the window (``keep_from_t``) is
    removed: the voxel map (:mod:`web.voxel_layer`) holds those points.
    """

    def __init__(
        self, scene: viser.SceneApi, style: MapStyle | None = None, node_points: int = 10_000
    ) -> None:
        if node_points <= 0:
            raise ValueError(f"node_points must be > 0, got {node_points}")
        self._scene = scene
        self.style = style or MapStyle()
        self.section = Section()
        self.walls = np.zeros((0, 2, 3), dtype=np.float32)
        #: the pose's s.d. over time, for the ``along-track σ`` colours (set by the viewer)
        self.pose_std: PoseStdLog | None = None
        self.visible = True
        self.node_points = node_points
        self._handles: dict[int, viser.PointCloudHandle] = {}
        self._sent: dict[int, tuple[int, int]] = {}  # node -> (points, projections) sent
        self._shown: dict[int, np.ndarray] = {}  # node -> xyz shown (for snapping)
        self._lineage: object | None = None
        #: Points sent to browsers so far.
        self.points_sent = 0

    @property
    def names(self) -> list[str]:
        """The chunk nodes in the scene, in order."""
        return [self._handles[i].name for i in sorted(self._handles)]

    def layout(self, chunk_size: int) -> tuple[int, int]:
        """(nodes per map chunk, points per node) for chunks of ``chunk_size``."""
        per_chunk = -(-chunk_size // self.node_points)
        return per_chunk, -(-chunk_size // per_chunk)

    def snapshot(
        self, store: MapStore, keep_from_t: float = -np.inf
    ) -> tuple[list[NodeUpdate], list[int]]:
        """The points of the nodes that grew or were re-projected since they were last
        sent, and the nodes to remove (all of them when ``store`` is a new map; those whose
        newest point is older than ``keep_from_t`` [s]). ``store`` is a
        :meth:`MapStore.snapshot` (projected here, outside the pipeline's lock)."""
        drop = []
        if store.lineage is not self._lineage:
            self._lineage = store.lineage
            drop = list(self._handles)
            self._sent.clear()
        per_chunk, length = self.layout(store.chunk_size)
        out = []
        for i, chunk in enumerate(store.chunks):
            old = chunk.last_time(chunk.size - 1) < keep_from_t
            for k in range(per_chunk):
                filled = min(max(chunk.size - k * length, 0), length)
                node = i * per_chunk + k
                if not filled:
                    continue
                lo = k * length
                if old or chunk.last_time(lo + filled - 1) < keep_from_t:
                    if node in self._handles and node not in drop:
                        drop.append(node)
                    continue
                if self._sent.get(node) != (filled, chunk.projections):
                    pts = chunk.project(lo, lo + filled)
                    out.append(
                        NodeUpdate(node, filled, chunk.projections, pts.xyz, pts.t, pts.range)
                    )
        return out, drop

    def apply(self, changed: list[NodeUpdate], drop: list[int] = ()) -> None:
        """Send the changed nodes and remove the dropped ones (outside the lock)."""
        for node in drop:
            handle = self._handles.pop(node, None)
            if handle is not None:
                handle.remove()
            self._sent.pop(node, None)
            self._shown.pop(node, None)
        for u in changed:
            keep = self.section.mask(u.xyz)
            xyz = u.xyz[keep]
            colors = self.style.colors(xyz, u.t[keep], u.rng[keep], self.walls, self.pose_std)
            handle = self._handles.get(u.node)
            if handle is not None:
                handle.points = xyz
                handle.colors = colors
            else:
                self._handles[u.node] = self._scene.add_point_cloud(
                    chunk_name(u.node),
                    xyz,
                    colors,
                    point_size=self.style.point_size,
                    point_shape="square",
                    precision="float32",
                    point_shading="flat",
                    visible=self.visible,
                )
            self._sent[u.node] = (u.filled, u.projections)
            self._shown[u.node] = xyz
            self.points_sent += len(xyz)

    def shown(self) -> np.ndarray:
        """The points shown now (M, 3) float32."""
        parts = list(self._shown.copy().values())
        return np.concatenate(parts) if parts else np.zeros((0, 3), dtype=np.float32)

    def restyle(self, style: MapStyle) -> None:
        """Change colours or point size; recolouring marks every chunk for re-sending."""
        if style == self.style:
            return
        recolor = style.colour_key() != self.style.colour_key()
        self.style = style
        for handle in self._handles.values():
            handle.point_size = style.point_size
        if recolor:
            self._sent.clear()

    def set_walls(self, walls: np.ndarray) -> None:
        """The wall segments for the ``wall distance`` colours."""
        changed = walls.shape != self.walls.shape or not np.array_equal(walls, self.walls)
        self.walls = walls
        if changed and self.style.color_mode == "wall distance":
            self._sent.clear()

    def set_section(self, section: Section) -> None:
        """Show only the points inside ``section`` (re-sends every node)."""
        if section != self.section:
            self.section = section
            self._sent.clear()

    def set_visible(self, visible: bool) -> None:
        """Show or hide every chunk."""
        self.visible = visible
        for handle in self._handles.values():
            handle.visible = visible


def decimated(n: int) -> np.ndarray:
    """Indices of at most ``MAX_SEGMENTS + 1`` of ``n`` poses, evenly spread, first and
    last kept."""
    if n <= MAX_SEGMENTS + 1:
        return np.arange(n)
    return np.unique(np.append(np.linspace(0, n - 1, MAX_SEGMENTS + 1).astype(int), n - 1))


def trajectory_segments(poses: np.ndarray, z: float = TRAJECTORY_Z_M) -> np.ndarray:
    """Line segments (N-1, 2, 3) float32 joining consecutive poses (N, >=2: x, y, ...),
    decimated to at most :data:`MAX_SEGMENTS` (:func:`decimated`)."""
    poses = poses[decimated(len(poses))]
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
        self._drawn: tuple[int, int] = (0, 0)

    def update(self, poses: np.ndarray, version: int = 0) -> None:
        """Redraw if the trajectory (N, >=2: x, y, ...) grew or its ``version`` changed
        (a smoothed trajectory changes its past without growing)."""
        if len(poses) < 2 or (len(poses), version) == self._drawn:
            return
        self._drawn = (len(poses), version)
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

    def clear(self) -> None:
        """Remove the drawn line (its source is gone, e.g. the smoother switched off)."""
        if self.handle is not None:
            self.handle.remove()
            self.handle = None
        self._drawn = (0, 0)

    def set_visible(self, visible: bool) -> None:
        """Show or hide the trajectory."""
        self.visible = visible
        if self.handle is not None:
            self.handle.visible = visible
