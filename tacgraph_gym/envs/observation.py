"""The env's observation: an estimate and its tactile input encoded as bounded float arrays.

Every value is in the gripper frame and clipped into its ``Box`` (NaN becomes 0), so each
observation lies in the space; the keys, shapes, units and bounds are tabulated in
:class:`tacgraph_gym.envs.peg_insertion.PegInsertionEnv`'s docstring. A trained policy
outside the env (:mod:`policies.learned`) encodes its input with the same functions.
"""

from __future__ import annotations

import math
from typing import Any, cast

import numpy as np
from gymnasium import spaces

from estimation.geometry.se3 import invert_pose, transform_points
from estimation.interface import Estimate, Observation, Particle
from tacgraph_gym.sim.world import Frame

__all__ = [
    "FORCE_BOUND_N",
    "LOG_VARIANCE_BOUNDS",
    "TORQUE_BOUND_NM",
    "TRANSLATION_BOUND_M",
    "estimate_observation",
    "float_observation_space",
    "log_variance",
    "particle_spread",
    "tactile_image_observation",
    "tactile_image_space",
    "weight_entropy",
]

#: Bound on translations and contact points, m.
TRANSLATION_BOUND_M = 0.3
#: Bounds on the log-diagonal of the rest covariance (ln rad², ln m²); the upper one also
#: stands for "unknown".
LOG_VARIANCE_BOUNDS = (-30.0, 5.0)
#: Bound on forces, N.
FORCE_BOUND_N = 50.0
#: Bound on torques, N·m.
TORQUE_BOUND_NM = 5.0


def float_observation_space(max_pokes: int) -> spaces.Dict:
    """The observation space without the pad images (what a policy on the estimate sees).

    Args:
        max_pokes: The env's pokes per episode; it bounds ``pokes_used``.
    """
    return spaces.Dict(
        {
            key: spaces.Box(np.float32(low), np.float32(high), shape, np.float32)
            for key, (shape, low, high) in _observation_bounds(max_pokes).items()
        }
    )


def tactile_image_space(resolution_px: tuple[int, int], stride: int) -> spaces.Box:
    """One pad's RGB image, every ``stride``-th pixel row and column: (H', W', 3) uint8.

    Args:
        resolution_px: The pad's (H, W).
        stride: Keep every n-th row and column.
    """
    height, width = resolution_px
    shape = (len(range(0, height, stride)), len(range(0, width, stride)), 3)
    return spaces.Box(0, 255, shape, np.uint8)


def tactile_image_observation(frame: Frame, stride: int) -> dict[str, np.ndarray]:
    """``tactile_left`` and ``tactile_right``: both pads' images at ``frame``, strided (copies)."""
    return {
        f"tactile_{side}": np.array(getattr(frame, side).rgb[::stride, ::stride], dtype=np.uint8)
        for side in ("left", "right")
    }


def _observation_bounds(max_pokes: int) -> dict[str, tuple[tuple[int, ...], Any, Any]]:
    """Key -> (shape, low, high) of the float observations."""
    wrench = np.repeat([FORCE_BOUND_N, TORQUE_BOUND_NM], 3)
    return {
        "rest_translation_m": ((3,), -TRANSLATION_BOUND_M, TRANSLATION_BOUND_M),
        "rest_rotation_6d": ((6,), -1.0, 1.0),
        "rest_log_variance": ((6,), *LOG_VARIANCE_BOUNDS),
        "particle_spread_m": ((1,), 0.0, TRANSLATION_BOUND_M),
        "particle_spread_rad": ((1,), 0.0, math.pi),
        "weight_entropy": ((1,), 0.0, 1.0),
        "contact_point_m": ((3,), -TRANSLATION_BOUND_M, TRANSLATION_BOUND_M),
        "contact_force_n": ((3,), -FORCE_BOUND_N, FORCE_BOUND_N),
        "grasp_wrench": ((6,), -wrench, wrench),
        "in_contact": ((1,), 0.0, 1.0),
        "pokes_used": ((1,), 0.0, float(max(max_pokes, 1))),  # a Box needs high > low
        "pokes_left": ((1,), 0.0, float(max(max_pokes, 1))),
    }


def estimate_observation(
    estimate: Estimate,
    observation: Observation,
    pokes_used: int,
    space: spaces.Dict,
    pokes_left: int = 0,
) -> dict[str, np.ndarray]:
    """The env's float observations from one estimate.

    Args:
        estimate: The estimator's output after the latest step.
        observation: The estimator's input at that step (measured wrench, contact flag,
            gripper pose).
        pokes_used: Pokes made so far.
        pokes_left: Pokes the budget still allows.
        space: The env's observation space; each value is clipped into its ``Box`` (and
            non-finite entries set to 0). Keys the space has beyond these are left out, and
            so are these keys where the space lacks them (a model saved before a key was
            added).

    Returns:
        key -> new float32 array, gripper frame.
    """
    rest_T = np.asarray(estimate.gripper_T_object_rest, float)
    gripper_T_world = invert_pose(observation.world_T_gripper)
    contact = np.zeros(3)
    if estimate.contact_point_world is not None:
        contact = transform_points(gripper_T_world, np.asarray(estimate.contact_point_world))
    force = np.zeros(3)
    if estimate.contact_force_world is not None:
        force = gripper_T_world[:3, :3] @ np.asarray(estimate.contact_force_world, float)
    spread_m, spread_rad = particle_spread(estimate.particles, rest_T)
    values = {
        "rest_translation_m": rest_T[:3, 3],
        "rest_rotation_6d": rest_T[:3, :2].T.reshape(6),
        "rest_log_variance": log_variance(estimate.rest_covariance),
        "particle_spread_m": [spread_m],
        "particle_spread_rad": [spread_rad],
        "weight_entropy": [weight_entropy(estimate.particles)],
        "contact_point_m": contact,
        "contact_force_n": force,
        "grasp_wrench": observation.grasp_wrench,
        "in_contact": [float(observation.in_contact)],
        "pokes_used": [float(pokes_used)],
        "pokes_left": [float(pokes_left)],
    }
    # One vector for all keys: NaN to 0, then each value clipped into its box (±inf to the
    # bounds), as one array operation rather than one per key.
    values = {key: value for key, value in values.items() if key in space.spaces}
    arrays = [np.ravel(np.asarray(value, float)) for value in values.values()]
    boxes = [cast(spaces.Box, space[key]) for key in values]
    flat = np.concatenate(arrays)
    flat[np.isnan(flat)] = 0.0
    low = np.concatenate([np.ravel(box.low) for box in boxes])
    high = np.concatenate([np.ravel(box.high) for box in boxes])
    flat = np.minimum(np.maximum(flat, low), high)
    result = {}
    start = 0
    for key, array, box in zip(values, arrays, boxes, strict=True):
        result[key] = flat[start : start + array.size].reshape(box.shape).astype(box.dtype)
        start += array.size
    return result


def _weights(particles: tuple[Particle, ...]) -> np.ndarray:
    """(K,) normalised weights; non-finite or negative ones count as 0, all 0 as uniform."""
    weights = np.array([p.weight for p in particles], float)
    weights = np.where(np.isfinite(weights) & (weights > 0), weights, 0.0)
    total = weights.sum()
    return weights / total if total > 0 else np.full(len(particles), 1.0 / len(particles))


def particle_spread(particles: tuple[Particle, ...], rest_T: np.ndarray) -> tuple[float, float]:
    """Weighted RMS distance (m) and angle (rad) of the particles' rest poses from ``rest_T``.

    The angle is not reduced by the object's symmetries; (0, 0) without particles.
    """
    if not particles:
        return 0.0, 0.0
    weights = _weights(particles)
    poses = np.stack([p.gripper_T_object_rest for p in particles])
    offsets_m = np.linalg.norm(poses[:, :3, 3] - rest_T[:3, 3], axis=1)
    # trace(R*^T R_k) = sum of the elementwise product: the angle of R*^T R_k, batched.
    cos = (np.einsum("ij,kij->k", rest_T[:3, :3], poses[:, :3, :3]) - 1.0) / 2.0
    angles_rad = np.arccos(np.clip(cos, -1.0, 1.0))
    return (
        float(np.sqrt(weights @ np.square(offsets_m))),
        float(np.sqrt(weights @ np.square(angles_rad))),
    )


def weight_entropy(particles: tuple[Particle, ...]) -> float:
    """-Σ w ln w / ln K in [0, 1]: 0 when one particle holds all the weight, 0 for K <= 1."""
    if len(particles) <= 1:
        return 0.0
    weights = _weights(particles)
    weights = weights[weights > 0]
    return float(-(weights @ np.log(weights)) / math.log(len(particles)))


def log_variance(covariance: np.ndarray | None) -> np.ndarray:
    """(6,) ln of the covariance's diagonal; the upper bound ("unknown") where it has none."""
    unknown = np.full(6, LOG_VARIANCE_BOUNDS[1])
    if covariance is None:
        return unknown
    diagonal = np.diag(np.asarray(covariance, float))
    with np.errstate(divide="ignore", invalid="ignore"):
        logs = np.log(diagonal)
    return np.where(np.isfinite(diagonal) & (diagonal > 0), logs, unknown)
