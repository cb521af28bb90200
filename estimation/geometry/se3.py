"""Rigid transforms as 4x4 numpy arrays.

Poses are named ``a_T_b``: the transform that maps points expressed in frame ``b`` into frame
``a`` (``a_p = a_T_b @ b_p`` in homogeneous coordinates). Rotation vectors (axis times angle,
rad) describe small rotations such as the in-hand displacement.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def make_pose(rotation: np.ndarray | None = None, translation_m=None) -> np.ndarray:
    """Builds a 4x4 pose from a (3, 3) rotation matrix and a (3,) translation in m."""
    pose = np.eye(4)
    if rotation is not None:
        pose[:3, :3] = rotation
    if translation_m is not None:
        pose[:3, 3] = translation_m
    return pose


def pose_from_rotvec(rotvec_rad, translation_m=None) -> np.ndarray:
    """Builds a 4x4 pose from a (3,) rotation vector in rad and a (3,) translation in m."""
    return make_pose(Rotation.from_rotvec(np.asarray(rotvec_rad, float)).as_matrix(), translation_m)


def invert_pose(a_T_b: np.ndarray) -> np.ndarray:
    """Returns ``b_T_a`` for a rigid ``a_T_b`` (exact: uses the transpose of the rotation)."""
    rotation_T = a_T_b[:3, :3].T
    b_T_a = np.zeros((4, 4))
    b_T_a[:3, :3] = rotation_T
    b_T_a[:3, 3] = -rotation_T @ a_T_b[:3, 3]
    b_T_a[3, 3] = 1.0
    return b_T_a


def transform_points(a_T_b: np.ndarray, b_p: np.ndarray) -> np.ndarray:
    """Maps (N, 3) points from frame b to frame a."""
    return b_p @ a_T_b[:3, :3].T + a_T_b[:3, 3]


def rotate_vectors(a_T_b: np.ndarray, b_v: np.ndarray) -> np.ndarray:
    """Rotates (N, 3) free vectors (directions, forces) from frame b to frame a."""
    return b_v @ a_T_b[:3, :3].T


def pose_to_rotvec(a_T_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Splits a pose into its (3,) rotation vector in rad and its (3,) translation in m."""
    return Rotation.from_matrix(a_T_b[:3, :3]).as_rotvec(), a_T_b[:3, 3].copy()


def pose_to_pos_quat(a_T_b: np.ndarray) -> tuple[list[float], list[float]]:
    """Position and (x, y, z, w) quaternion, the order PyBullet uses."""
    return a_T_b[:3, 3].tolist(), Rotation.from_matrix(a_T_b[:3, :3]).as_quat().tolist()


def pose_from_pos_quat(position_m, quaternion_xyzw) -> np.ndarray:
    """Inverse of :func:`pose_to_pos_quat` (written out: it runs at every simulator step)."""
    x, y, z, w = quaternion_xyzw
    norm = x * x + y * y + z * z + w * w
    s = 2.0 / norm
    px, py, pz = position_m
    return np.array(
        [
            [1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w), px],
            [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w), py],
            [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y), pz],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def rotation_angle_rad(a_T_b: np.ndarray) -> float:
    """The angle of the rotation part of a pose, in rad, in [0, pi]."""
    cos = (np.trace(a_T_b[:3, :3]) - 1.0) / 2.0
    return float(np.arccos(np.clip(cos, -1.0, 1.0)))
