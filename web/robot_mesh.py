"""The 3D Robotino: chassis, three omni wheels, the bridge and the laser, from real sizes.

The original program's ``Robot3D``. Everything is built in the robot frame (x forward,
y left, z up, origin on the floor below the centre) as triangle meshes (vertices (V, 3)
float32 [m], faces (F, 3) uint32, counter-clockwise seen from outside):

- chassis: a cylinder of :data:`CHASSIS_DIAMETER_M`, from the wheels' axle height up to
  :data:`CHASSIS_HEIGHT_M` (Robotino 2: 370 mm across, 210 mm tall);
- wheels: cylinders of radius ``layout.rw`` whose axes point radially, centred at
  ``layout.rb`` (x, y) = rb (cos a_i, sin a_i) for the mounting angles
  a_i of :data:`drivers.omnidrive.WHEEL_ANGLES` (60, 180, 300 deg) and at height rw, so
  they touch the floor;
- bridge: two posts from the chassis top and a plate just below the laser;
- laser: the Hokuyo URG-04LX's 50 x 50 x 70 mm body (green) at the mount pose
  ``T = mount.matrix()`` (robot <- laser): laser-frame vertices p map to T p, so the
  scanner's own z axis (out of its top) follows the mount's rotation.

:class:`RobotModel` adds these under one scene frame (``/robot``) and moves only that
frame: the meshes are sent once, a pose update is one small message.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import viser

from drivers.omnidrive import WHEEL_ANGLES, DriveLayout
from server.core.params import LaserMount

CHASSIS_DIAMETER_M = 0.37
CHASSIS_HEIGHT_M = 0.21
WHEEL_WIDTH_M = 0.03
#: URG-04LX body: width (x), depth (y), height (z) in the laser frame [m].
LASER_SIZE_M = (0.05, 0.05, 0.07)
BRIDGE_POST_RADIUS_M = 0.012
BRIDGE_PLATE_THICKNESS_M = 0.01

CHASSIS_RGB = (190, 190, 195)
WHEEL_RGB = (40, 40, 40)
BRIDGE_RGB = (150, 150, 160)
LASER_RGB = (40, 200, 60)


@dataclass(frozen=True)
class MeshPart:
    """One coloured triangle mesh in the robot frame."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    color: tuple[int, int, int]


def cylinder(radius: float, length: float, segments: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """A closed cylinder along +z from z = 0 to z = ``length``, centred on the z axis."""
    a = np.linspace(0.0, 2.0 * math.pi, segments, endpoint=False)
    ring = np.column_stack([radius * np.cos(a), radius * np.sin(a)])
    bottom = np.column_stack([ring, np.zeros(segments)])
    top = np.column_stack([ring, np.full(segments, length)])
    centres = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, length]])
    vertices = np.vstack([bottom, top, centres])
    i = np.arange(segments)
    j = (i + 1) % segments
    cb, ct = 2 * segments, 2 * segments + 1
    side = np.vstack(
        [np.column_stack([i, j, j + segments]), np.column_stack([i, j + segments, i + segments])]
    )
    caps = np.vstack(
        [
            np.column_stack([np.full(segments, cb), j, i]),
            np.column_stack([np.full(segments, ct), i + segments, j + segments]),
        ]
    )
    return vertices, np.vstack([side, caps])


def box(size: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """A box of ``size`` (x, y, z) [m] centred on the origin."""
    hx, hy, hz = (s / 2.0 for s in size)
    vertices = np.array(
        [[x, y, z] for z in (-hz, hz) for y in (-hy, hy) for x in (-hx, hx)], dtype=float
    )
    faces = np.array(
        [
            [0, 2, 1], [1, 2, 3],  # bottom (z-)
            [4, 5, 6], [5, 7, 6],  # top (z+)
            [0, 1, 4], [1, 5, 4],  # y-
            [2, 6, 3], [3, 6, 7],  # y+
            [0, 4, 2], [2, 4, 6],  # x-
            [1, 3, 5], [3, 7, 5],  # x+
        ]
    )  # fmt: skip
    return vertices, faces


def transformed(vertices: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Vertices (V, 3) mapped by a 4x4 homogeneous transform."""
    return vertices @ matrix[:3, :3].T + matrix[:3, 3]


def _pose(rotation: np.ndarray, translation: tuple[float, float, float]) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rotation
    m[:3, 3] = translation
    return m


def _merge(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    vertices, faces, offset = [], [], 0
    for v, f in parts:
        vertices.append(v)
        faces.append(f + offset)
        offset += len(v)
    return np.vstack(vertices), np.vstack(faces)


def _part(name: str, mesh: tuple[np.ndarray, np.ndarray], rgb: tuple[int, int, int]) -> MeshPart:
    v, f = mesh
    return MeshPart(name, v.astype(np.float32), f.astype(np.uint32), rgb)


def robot_parts(layout: DriveLayout, mount: LaserMount) -> list[MeshPart]:
    """The Robotino's meshes in the robot frame (see the module docstring)."""
    chassis_v, chassis_f = cylinder(CHASSIS_DIAMETER_M / 2.0, CHASSIS_HEIGHT_M - layout.rw)
    chassis = (chassis_v + np.array([0.0, 0.0, layout.rw]), chassis_f)

    wheels = []
    for a in WHEEL_ANGLES:
        v, f = cylinder(layout.rw, WHEEL_WIDTH_M, segments=24)
        v = v - np.array([0.0, 0.0, WHEEL_WIDTH_M / 2.0])
        radial = np.array([math.cos(a), math.sin(a), 0.0])
        tangent = np.array([-math.sin(a), math.cos(a), 0.0])
        # Columns: the cylinder's x, y, z axes in the robot frame (z = the wheel axle).
        rot = np.column_stack([tangent, [0.0, 0.0, 1.0], radial])
        centre = (layout.rb * math.cos(a), layout.rb * math.sin(a), layout.rw)
        wheels.append((transformed(v, _pose(rot, centre)), f))

    laser_v, laser_f = box(LASER_SIZE_M)
    laser = (transformed(laser_v, mount.matrix()), laser_f)

    # The bridge: two posts at the laser's sides, a plate under the laser's lowest corner.
    plate_top = max(CHASSIS_HEIGHT_M + BRIDGE_PLATE_THICKNESS_M, float(laser[0][:, 2].min()))
    plate_v, plate_f = box((0.08, 0.20, BRIDGE_PLATE_THICKNESS_M))
    plate_centre = (mount.x, mount.y, plate_top - BRIDGE_PLATE_THICKNESS_M / 2.0)
    bridge = [(plate_v + plate_centre, plate_f)]
    post_len = plate_top - BRIDGE_PLATE_THICKNESS_M - CHASSIS_HEIGHT_M
    if post_len > 0.0:
        for side in (-1.0, 1.0):
            v, f = cylinder(BRIDGE_POST_RADIUS_M, post_len, segments=12)
            post_base = np.array([mount.x, mount.y + side * 0.085, CHASSIS_HEIGHT_M])
            bridge.append((v + post_base, f))

    return [
        _part("chassis", chassis, CHASSIS_RGB),
        _part("wheels", _merge(wheels), WHEEL_RGB),
        _part("bridge", _merge(bridge), BRIDGE_RGB),
        _part("laser", laser, LASER_RGB),
    ]


def yaw_wxyz(theta: float) -> tuple[float, float, float, float]:
    """The unit quaternion (w, x, y, z) of a rotation by ``theta`` [rad] about +z."""
    return (math.cos(theta / 2.0), 0.0, 0.0, math.sin(theta / 2.0))


class RobotModel:
    """The robot in a viser scene: meshes under ``/robot``, moved by :meth:`set_pose`."""

    ROOT = "/robot"

    def __init__(self, scene: viser.SceneApi, layout: DriveLayout, mount: LaserMount) -> None:
        self._scene = scene
        self.frame = scene.add_frame(self.ROOT, show_axes=False)
        self._meshes: list[viser.MeshHandle] = []
        self.layout, self.mount = layout, mount
        self._build()

    def _build(self) -> None:
        for handle in self._meshes:
            handle.remove()
        self._meshes = [
            self._scene.add_mesh_simple(
                f"{self.ROOT}/{p.name}", p.vertices, p.faces, color=p.color, flat_shading=False
            )
            for p in robot_parts(self.layout, self.mount)
        ]

    def rebuild(self, layout: DriveLayout, mount: LaserMount) -> None:
        """Re-send the meshes if the drive layout or the laser mount changed."""
        if (layout, mount) != (self.layout, self.mount):
            self.layout, self.mount = layout, mount
            self._build()

    def set_pose(self, x: float, y: float, theta: float) -> None:
        """Move the robot to world pose (x, y [m], theta [rad]); only the frame is updated."""
        self.frame.position = (x, y, 0.0)
        self.frame.wxyz = yaw_wxyz(theta)

    @property
    def visible(self) -> bool:
        """Whether the robot is drawn."""
        return self.frame.visible

    @visible.setter
    def visible(self, value: bool) -> None:
        self.frame.visible = value
