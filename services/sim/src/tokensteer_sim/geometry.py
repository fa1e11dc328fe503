"""Small rotation helpers (quaternions are (w, x, y, z), as MuJoCo writes them)."""

from __future__ import annotations

import numpy as np


def quat_from_axis_angle(axis: np.ndarray | tuple, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


def quat_from_rpy(rpy: np.ndarray | tuple) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes X, then Y, then Z) as a quaternion."""
    r, p, y = rpy
    qx = quat_from_axis_angle((1, 0, 0), r)
    qy = quat_from_axis_angle((0, 1, 0), p)
    qz = quat_from_axis_angle((0, 0, 1), y)
    return quat_mul(qz, quat_mul(qy, qx))


def mat_to_quat(m: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(m, dtype=float).reshape(9))
    return q


def look_at_quat(pos: np.ndarray | tuple, target: np.ndarray | tuple, up: np.ndarray | tuple = (0, 0, 1)) -> np.ndarray:
    """Orientation of a MuJoCo camera at `pos` looking at `target` (cameras look along -z, y up)."""
    pos, target, up = (np.asarray(v, dtype=float) for v in (pos, target, up))
    back = pos - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    cam_up = np.cross(back, right)
    return mat_to_quat(np.stack([right, cam_up, back], axis=1))


def yaw_quat(yaw: float) -> np.ndarray:
    return quat_from_axis_angle((0, 0, 1), yaw)
