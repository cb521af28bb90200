"""Rigid transforms as 4x4 numpy arrays, and the checks every public entry point uses.

Poses are named ``a_T_b``: the transform that maps points expressed in frame ``b`` into frame
``a`` (``a_p = a_T_b @ b_p`` in homogeneous coordinates). Rotation vectors (axis times angle,
rad) describe small rotations such as the in-hand displacement.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

_RIGID_TOL = 1e-6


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


def check_finite(name: str, value, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """Returns ``value`` as a float array, or raises ValueError naming what is wrong.

    Args:
        name: How the caller calls the argument, for the message.
        value: Anything numpy can turn into a float array.
        shape: The expected shape; ``-1`` matches any length along that axis.
    """
    if type(value) is np.ndarray and value.dtype == np.float64:
        array = value  # the common case, on the estimator's hot path: no conversion
    else:
        try:
            array = np.asarray(value, dtype=float)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{name} must be numeric, got {type(value).__name__}") from error
    if shape is not None:
        matches = array.ndim == len(shape)
        if matches:
            for want, got in zip(shape, array.shape, strict=True):
                if want != -1 and want != got:
                    matches = False
        if not matches:
            want = "x".join("N" if s == -1 else str(s) for s in shape)
            raise ValueError(f"{name} must have shape ({want}), got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contains NaN or inf: {array!r}")
    return array


def check_positive_int(name: str, value) -> int:
    """Returns ``value`` as an int if it is a positive integer (not a bool), else raises
    ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def check_rigid_transform(name: str, a_T_b) -> np.ndarray:
    """Returns ``a_T_b`` as a (4, 4) float array if it is a proper rigid transform.

    Raises:
        ValueError: If it is not 4x4, not finite, its rotation is not orthonormal with
            determinant +1, or its last row is not [0, 0, 0, 1].
    """
    pose = check_finite(name, a_T_b, (4, 4))
    rotation = pose[:3, :3]
    if not np.allclose(rotation.T @ rotation, np.eye(3), atol=_RIGID_TOL):
        raise ValueError(
            f"{name} is not a rigid transform: its rotation block is not orthonormal "
            f"(|R^T R - I| = {np.abs(rotation.T @ rotation - np.eye(3)).max():.2e})"
        )
    if np.linalg.det(rotation) < 0:
        raise ValueError(f"{name} is not a rigid transform: its rotation is a reflection (det < 0)")
    if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0], atol=_RIGID_TOL):
        raise ValueError(f"{name} is not a rigid transform: last row is {pose[3]}, not [0 0 0 1]")
    return pose
