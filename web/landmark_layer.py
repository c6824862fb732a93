"""The landmarks in the scene: walls as floor lines and translucent planes, corners with
their uncertainty ellipse.

Scene tree (world frame, z up, metres)::

    /landmarks/walls        one line segment per wall, just above the floor
    /landmarks/wall_planes  one translucent quad per wall, floor to the ceiling height found
    /landmarks/corners      one marker point per corner
    /landmarks/ellipses     each corner's 95 % uncertainty ellipse, as line segments

Every node is rebuilt when the :class:`server.core.landmarks.detection.Landmarks` object
changes (the pipeline re-detects when the landmark parameters change or the map grew, and
returns the same object otherwise), so an unchanged set sends nothing.
"""

from __future__ import annotations

import math

import numpy as np
import viser

from server.core.landmarks.detection import Landmarks

#: Walls and ellipses are drawn this high [m] above the floor (above the trajectories).
FLOOR_Z_M = 0.02
#: Planes reach this high [m] when no ceiling height was found.
DEFAULT_CEILING_M = 2.5
#: 95 % of a 2-D Gaussian lies within sqrt(chi2(2, 0.95)) = 2.448 sigma (Mahalanobis).
ELLIPSE_SCALE = math.sqrt(5.991)
ELLIPSE_SEGMENTS = 32
WALL_RGB = (255, 140, 0)
CORNER_RGB = (230, 30, 200)
PLANE_OPACITY = 0.25


def wall_segments(landmarks: Landmarks, z: float = FLOOR_Z_M) -> np.ndarray:
    """(W, 2, 3) float32: each wall's start and end points at height ``z`` [m]."""
    out = np.zeros((len(landmarks.walls), 2, 3), dtype=np.float32)
    for i, w in enumerate(landmarks.walls):
        out[i, 0, :2] = w.line.start
        out[i, 1, :2] = w.line.end
    out[:, :, 2] = z
    return out


def wall_planes(segments: np.ndarray, height_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (4W, 3) and faces (2W, 3) of one vertical quad per wall segment, from the
    floor to ``height_m`` (drawn double-sided)."""
    n = len(segments)
    v = np.zeros((4 * n, 3), dtype=np.float32)
    for k, (i, z) in enumerate(((0, 0.0), (1, 0.0), (1, height_m), (0, height_m))):
        v[k::4, :2] = segments[:, i, :2]
        v[k::4, 2] = z
    base = 4 * np.arange(n, dtype=np.uint32)[:, None]
    quad = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)
    faces = (base[:, None, :] + quad[None, :, :]).reshape(-1, 3)
    return v, faces


def ellipse_segments(
    xy: np.ndarray, cov: np.ndarray, z: float = FLOOR_Z_M, scale: float = ELLIPSE_SCALE
) -> np.ndarray:
    """(ELLIPSE_SEGMENTS, 2, 3) float32: the ellipse (p - xy)^T cov^-1 (p - xy) = scale^2.

    With cov = V diag(l1, l2) V^T, the points are xy + scale V diag(sqrt l) (cos a, sin a).
    """
    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    axes = vecs * (scale * np.sqrt(np.clip(vals, 0.0, None)))
    a = np.linspace(0.0, 2.0 * math.pi, ELLIPSE_SEGMENTS + 1)
    ring = xy[None, :] + np.column_stack([np.cos(a), np.sin(a)]) @ axes.T
    pts = np.column_stack([ring, np.full(len(ring), z)]).astype(np.float32)
    return np.stack([pts[:-1], pts[1:]], axis=1)


class LandmarkLayer:
    """The landmark nodes (see the module docstring)."""

    def __init__(self, scene: viser.SceneApi) -> None:
        self._scene = scene
        self.visible = True
        self.landmarks: Landmarks | None = None
        #: The wall segments drawn now (W, 2, 3), for tests and the measuring tools.
        self.segments = np.zeros((0, 2, 3), dtype=np.float32)
        self._handles: dict[str, viser.SceneNodeHandle] = {}

    @property
    def counts(self) -> tuple[int, int]:
        """(walls, corners) drawn."""
        lm = self.landmarks
        return (len(lm.walls), len(lm.corners)) if lm is not None else (0, 0)

    def update(self, landmarks: Landmarks) -> bool:
        """Redraw if ``landmarks`` is not the set drawn; True if it redrew."""
        if landmarks is self.landmarks:
            return False
        self.landmarks = landmarks
        self.segments = wall_segments(landmarks)
        height = landmarks.ceiling.height_m if landmarks.ceiling else DEFAULT_CEILING_M
        for name in list(self._handles):
            self._handles.pop(name).remove()
        scene, vis = self._scene, self.visible
        if len(self.segments):
            self._handles["walls"] = scene.add_line_segments(
                "/landmarks/walls",
                self.segments,
                np.array(WALL_RGB, dtype=np.uint8),
                thickness=4.0,
                thickness_units="screen",
                visible=vis,
            )
            vertices, faces = wall_planes(self.segments, height)
            self._handles["wall_planes"] = scene.add_mesh_simple(
                "/landmarks/wall_planes",
                vertices,
                faces,
                color=WALL_RGB,
                opacity=PLANE_OPACITY,
                flat_shading=True,
                side="double",
                cast_shadow=False,
                receive_shadow=False,
                visible=vis,
            )
        if landmarks.corners:
            xy = np.array([c.xy for c in landmarks.corners], dtype=np.float32)
            pts = np.column_stack([xy, np.full(len(xy), FLOOR_Z_M, dtype=np.float32)])
            self._handles["corners"] = scene.add_point_cloud(
                "/landmarks/corners",
                pts,
                np.array(CORNER_RGB, dtype=np.uint8),
                point_size=0.12,
                point_shape="circle",
                visible=vis,
            )
            rings = np.concatenate([ellipse_segments(c.xy, c.cov) for c in landmarks.corners])
            self._handles["ellipses"] = scene.add_line_segments(
                "/landmarks/ellipses",
                rings,
                np.array(CORNER_RGB, dtype=np.uint8),
                thickness=2.0,
                thickness_units="screen",
                visible=vis,
            )
        return True

    def set_visible(self, visible: bool) -> None:
        """Show or hide every landmark node."""
        self.visible = visible
        for handle in self._handles.values():
            handle.visible = visible
