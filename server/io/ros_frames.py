"""Frames and rotations shared by the ROS bag import and export.

ROS conventions (REP 103/105): x forward, y left, z up; quaternions (x, y, z, w), Hamilton,
active; a transform parent <- child maps child coordinates into the parent:
``p_parent = R p_child + t``. The laser mount (:class:`server.core.params.LaserMount`) is
robot <- laser with ``R = Rz(yaw) Ry(pitch) Rx(roll)``.
"""

from __future__ import annotations

import math

import numpy as np

from server.core.params import LaserMount

#: |cos(pitch)| below this: roll and yaw are not separable (gimbal lock); roll is set to 0.
GIMBAL_EPS = 1e-9


def yaw_quaternion(theta: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``theta`` [rad] about z."""
    return (0.0, 0.0, math.sin(theta / 2), math.cos(theta / 2))


def quaternion_yaw(x: float, y: float, z: float, w: float) -> float:
    """The heading [rad] of a quaternion: atan2(2 (w z + x y), 1 - 2 (y^2 + z^2))."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quaternion_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """The 3x3 rotation of a (not necessarily unit) quaternion."""
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not n > 0:
        raise ValueError("a rotation quaternion must not be zero")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a 3x3 rotation matrix (Shepperd's method, w >= 0)."""
    tr = float(np.trace(r))
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = ((r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4)
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = (s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s)
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = ((r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = ((r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4, (r[1, 0] - r[0, 1]) / s)
    x, y, z, w = (float(v) for v in q)
    return (-x, -y, -z, -w) if w < 0 else (x, y, z, w)


def transform_matrix(
    translation: tuple[float, float, float], rotation: tuple[float, float, float, float]
) -> np.ndarray:
    """The 4x4 homogeneous transform of a translation and an (x, y, z, w) quaternion."""
    m = np.eye(4)
    m[:3, :3] = quaternion_matrix(*rotation)
    m[:3, 3] = translation
    return m


def mount_from_matrix(m: np.ndarray) -> LaserMount:
    """The :class:`LaserMount` (robot <- laser) of a 4x4 transform.

    R = Rz(yaw) Ry(pitch) Rx(roll): pitch = asin(-R20), roll = atan2(R21, R22),
    yaw = atan2(R10, R00); at pitch = +-pi/2 (the push-broom mount) roll is 0 and
    yaw = atan2(-R01, R11).
    """
    r = m[:3, :3]
    pitch = math.asin(max(-1.0, min(1.0, -float(r[2, 0]))))
    if abs(math.cos(pitch)) < GIMBAL_EPS or math.hypot(r[2, 1], r[2, 2]) < GIMBAL_EPS:
        roll, yaw = 0.0, math.atan2(-float(r[0, 1]), float(r[1, 1]))
    else:
        roll = math.atan2(float(r[2, 1]), float(r[2, 2]))
        yaw = math.atan2(float(r[1, 0]), float(r[0, 0]))
    x, y, z = (float(v) for v in m[:3, 3])
    return LaserMount(x=x, y=y, z=z, roll=roll, pitch=pitch, yaw=yaw)
