"""The paper's error metrics: pose error as ADD, contact-point and contact-force errors.

ADD (Average 3D Distance, as in Bauza et al.) is the mean distance between the object's
surface points placed by the estimated pose and by the true pose. It is zero only for the
true pose (up to the object's symmetries, which it does not forgive: it is ADD, not ADD-S).
"""

from __future__ import annotations

import numpy as np
import trimesh

from estimation.geometry.sdf import ExactSignedDistance, mesh_hash
from estimation.geometry.se3 import transform_points
from estimation.validate import check_finite, check_positive_int, check_rigid_transform

# symmetry_group's results by (mesh hash, tolerance, max order): a mesh's group is fixed.
_SYMMETRY_CACHE: dict[tuple[str, float, int], tuple[np.ndarray, ...]] = {}


def surface_points(mesh: trimesh.Trimesh, count: int = 1000, seed: int = 0) -> np.ndarray:
    """Points spread uniformly by area over the mesh surface, the same for the same seed.

    Args:
        mesh: The object's surface, object frame, m.
        count: How many points.
        seed: Seed of the sampler (a private generator: the global RNG is untouched).

    Returns:
        (count, 3) points on the surface, object frame, m.

    Raises:
        ValueError: If ``count`` is not a positive integer or the mesh has no area.
    """
    check_positive_int("count", count)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0 or mesh.area <= 0.0:
        raise ValueError("mesh must be a trimesh.Trimesh with at least one face of positive area")
    points, _ = trimesh.sample.sample_surface(mesh, int(count), seed=np.random.default_rng(seed))
    return np.asarray(points, dtype=float)


def add_m(object_points, world_T_estimate, world_T_truth, symmetries=None) -> float:
    """Average 3D Distance between the points placed by the estimated and the true pose.

    Args:
        object_points: (N, 3) points, object frame, m; N >= 1 (see :func:`surface_points`).
        world_T_estimate: (4, 4) estimated object pose.
        world_T_truth: (4, 4) true object pose, same world frame.
        symmetries: Optional (4, 4) object-frame transforms that map the object onto itself
            (see :func:`symmetry_group`). ADD is then the smallest over them: a pose that
            differs from the truth by a symmetry of the object is the same physical state,
            which no sensor can tell apart (as ADD-S does for symmetric objects).

    Returns:
        min_S mean_i |world_T_estimate S p_i - world_T_truth p_i|, m.

    Raises:
        ValueError: For an empty, non-finite or non-(N, 3) point array or a non-rigid pose.
    """
    object_p = check_finite("object_points", object_points, (-1, 3))
    if len(object_p) == 0:
        raise ValueError("object_points is empty; ADD needs at least one point")
    estimate = check_rigid_transform("world_T_estimate", world_T_estimate)
    truth = check_rigid_transform("world_T_truth", world_T_truth)
    true_p = transform_points(truth, object_p)
    if symmetries is None:
        return _mean_distance_m(transform_points(estimate, object_p), true_p)
    symmetries = list(symmetries)
    # A symmetry's ADD is at least the weighted distance between the means of the points'
    # groups (the mean of norms bounds the norm of the mean, group by group), so only those
    # whose bound is below the best ADD so far need their points placed, lowest bound first.
    # A cylinder's 256 symmetries need a handful: the same minimum as trying every one.
    means, weights = _group_means(object_p)
    true_means = transform_points(truth, means)
    placements = estimate @ np.asarray(symmetries)
    placed_means = np.einsum("sij,cj->sci", placements[:, :3, :3], means)
    placed_means += placements[:, None, :3, 3]
    bounds = np.linalg.norm(placed_means - true_means, axis=2) @ weights
    best = np.inf
    for index in np.argsort(bounds, kind="stable"):
        if bounds[index] * (1.0 - 1e-9) >= best:
            break
        placed = transform_points(estimate @ symmetries[index], object_p)
        best = min(best, _mean_distance_m(placed, true_p))
    return best


def _mean_distance_m(a_p: np.ndarray, b_p: np.ndarray) -> float:
    """Mean distance between (N, 3) corresponding points, m."""
    return float(np.mean(np.linalg.norm(a_p - b_p, axis=1)))


def _group_means(points: np.ndarray, cells: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """The (N, 3) points grouped by a ``cells``³ grid over their box: (G, 3) means, (G,) shares."""
    low, high = points.min(axis=0), points.max(axis=0)
    cell = np.floor((points - low) / np.maximum(high - low, 1e-12) * cells).astype(int)
    cell = np.clip(cell, 0, cells - 1) @ np.array([cells * cells, cells, 1])
    order = np.argsort(cell, kind="stable")
    _, starts, counts = np.unique(cell[order], return_index=True, return_counts=True)
    means = np.add.reduceat(points[order], starts, axis=0) / counts[:, None]
    return means, counts / len(points)


def symmetry_group(
    mesh: trimesh.Trimesh, tolerance_m: float = 2e-4, max_order: int = 128
) -> tuple[np.ndarray, ...]:
    """The proper rotations that map ``mesh`` onto itself, about its centre of mass.

    Tries rotations by 2π/n about each principal axis of inertia (n up to ``max_order``,
    the largest n that is a symmetry wins) and closes the set under composition.

    Returns:
        Tuple of (4, 4) object-frame transforms, identity first.
    """
    key = (mesh_hash(mesh), tolerance_m, max_order)
    if key in _SYMMETRY_CACHE:
        return _SYMMETRY_CACHE[key]
    probe = surface_points(mesh, 400, seed=1)
    center = np.asarray(mesh.center_mass)
    distance = ExactSignedDistance(mesh)

    def maps_onto_itself(rotation: np.ndarray) -> bool:
        # The first 32 probes reject most candidate orders at a tenth of the cost.
        for points in (probe[:32], probe[32:]):
            moved = (points - center) @ rotation.T + center
            if float(np.abs(distance.value(moved)).max()) >= tolerance_m:
                return False
        return True

    generators = []
    for axis in np.asarray(mesh.principal_inertia_vectors):
        for order in range(max_order, 1, -1):
            angle = 2 * np.pi / order
            rotation = trimesh.transformations.rotation_matrix(angle, axis)[:3, :3]
            if maps_onto_itself(rotation):
                generators.append(rotation)
                break
    group = [np.eye(3)]
    known = np.empty((4 * max_order + 1, 3, 3))  # the group so far, for one vectorised test
    known[0] = np.eye(3)
    frontier = list(generators)
    while frontier and len(group) < 4 * max_order:
        rotation = frontier.pop()
        if np.any(np.abs(known[: len(group)] - rotation).max(axis=(1, 2)) <= 1e-6):
            continue
        known[len(group)] = rotation
        group.append(rotation)
        frontier.extend(rotation @ generator for generator in generators)
    transforms = []
    for rotation in group:
        transform = np.eye(4)
        transform[:3, :3] = rotation
        transform[:3, 3] = center - rotation @ center
        transforms.append(transform)
    _SYMMETRY_CACHE[key] = tuple(transforms)
    return _SYMMETRY_CACHE[key]


def contact_error_m(estimate_point, truth_point) -> float | None:
    """Distance between the estimated and the true (3,) contact point, m, same frame.

    Returns:
        The Euclidean distance, or None when either point is None (no contact estimated or
        none happened).
    """
    return _vector_error("estimate_point", estimate_point, "truth_point", truth_point)


def force_error_n(estimate_force, truth_force) -> float | None:
    """Norm of the difference of the estimated and true (3,) contact forces, N, same frame.

    Returns:
        The Euclidean norm, or None when either force is None.
    """
    return _vector_error("estimate_force", estimate_force, "truth_force", truth_force)


def _vector_error(estimate_name, estimate, truth_name, truth) -> float | None:
    if estimate is None or truth is None:
        return None
    difference = check_finite(estimate_name, estimate, (3,)) - check_finite(truth_name, truth, (3,))
    return float(np.linalg.norm(difference))
