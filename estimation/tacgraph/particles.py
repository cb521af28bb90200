"""Rest-pose particles: a grasp-direction heuristic, refined by ICP (paper section IV-D).

A parallel gripper holds an object between two flat gels, so at the touched points the pads'
normals (gripper ±y) are anti-parallel to the object's surface normals, and the two touched
sides are one object width apart along the closing axis (after Bauza et al., Tac2Pose). The
candidates are: closing axes along object face normals, and then along directions perpendicular
to the insertion axis (pads across edges), whose width matches the observed width between the
two pads' deepest points; rotations about the closing axis over the half circle in
which the object's insertion axis (object -z) points out of the hand; and a few offsets along
the fingers. Each is refined by point-to-surface ICP (Gauss-Newton on the object SDF of the
observed points, damped so the directions the touch leaves open stay where they started), and
the best distinct ones are kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.distance import cdist
from scipy.spatial.transform import Rotation

from estimation.factors.residuals import geometric_consistency_jacobian, huber_residual
from estimation.geometry.sdf import SdfConfig, signed_distance_field
from estimation.geometry.se3 import invert_pose, make_pose, transform_points
from estimation.interface import Observation, Scene


@dataclass(frozen=True)
class ParticleConfig:
    """How the initial rest-pose particles are drawn. Lengths in m, angles in rad.

    Attributes:
        directions: Closing-axis candidates (distinct face normals) to try. Curved faces
            match the observed width along many normals: with 8, a quarter cylinder's
            grasp was missed (final ADD 23 mm in one episode of ten; 16 keeps all ten under
            1 mm).
        rotations: Rotations about the closing axis per direction, over half a turn.
        offsets: Offsets along the fingers per (direction, rotation).
        tip_range_m: Where along gripper +z the object's far end may start.
        width_tolerance_m: Face pairs whose width differs more from the observed one are skipped.
        icp_iterations: Damped Gauss-Newton steps per candidate.
        icp_damping: Levenberg damping, relative to the Gauss-Newton matrix's trace.
        icp_huber_m: Huber threshold of the ICP residuals (camera clouds have outliers).
        distinct_m: Particles closer than this (m, rotation counted at 20 mm) are duplicates.
        icp_bounded: ICP takes the object SDF's cheap bound off its grid, not the exact
            distance (see :func:`icp_refine_many`).
        icp_prune_after: After this many ICP steps only the 2 × (particles asked for)
            lowest-cost candidates go on (None: all go on; see :func:`icp_refine_many`).
    """

    directions: int = 16
    rotations: int = 8
    offsets: int = 2
    tip_range_m: tuple[float, float] = (0.03, 0.06)
    width_tolerance_m: float = 0.003
    icp_iterations: int = 12
    icp_damping: float = 1e-3
    icp_huber_m: float = 1.5e-3
    distinct_m: float = 0.002
    icp_bounded: bool = False
    icp_prune_after: int | None = None

    def __post_init__(self):
        prune = self.icp_prune_after
        if prune is not None and (
            isinstance(prune, bool) or not isinstance(prune, int) or prune < 0
        ):
            raise ValueError(f"icp_prune_after must be an integer >= 0 or None, got {prune!r}")


def icp_refine(rest_T, points_gripper, object_sdf, iterations: int, damping: float, huber_m=0.0):
    """Point-to-surface ICP: damped Gauss-Newton on sum_i SDF(o_r⁻¹ P_i)² (Huber beyond
    ``huber_m``, so stray points do not drag the fit).

    Returns:
        The refined (4, 4) rest pose and its mean (robust) squared residual (m²).
    """
    poses, costs = icp_refine_many(
        np.asarray(rest_T, float)[None], points_gripper, object_sdf, iterations, damping, huber_m
    )
    return poses[0], float(costs[0])


def icp_refine_many(
    rest_T: np.ndarray,
    points_gripper,
    object_sdf,
    iterations: int,
    damping: float,
    huber_m=0.0,
    bounded: bool = False,
    prune_after: int | None = None,
    prune_keep: int | None = None,
):
    """:func:`icp_refine` of C candidate poses at once: every candidate's points go to the SDF
    in one call, and the 6 x 6 systems are solved together (one candidate at a time spent
    most of its time in per-call overhead: 1.5 ms a candidate, against 0.1 ms batched). A
    candidate stops at its first step that does not lower its cost.

    Args:
        rest_T: (C, 4, 4) starting rest poses.
        points_gripper: (N, 3) observed points, gripper frame, m.
        bounded: Off the object's grid, use the SDF's cheap upper bound
            (:meth:`~estimation.geometry.sdf.SignedDistanceField.evaluate_bounded`), not the exact
            distance: such points are 10 mm or more from the object, deep in the Huber
            loss's linear part.
        prune_after: After this many steps only the ``prune_keep`` lowest-cost candidates
            go on; the others keep the pose and cost they reached (None: all go on). Four
            steps sort them: on the curved objects, the 48 best at the end ranked in the
            best 63 after four of twelve, and every one that ties the best at the end was
            within 2× of the best after four (of 768 candidates).
        prune_keep: How many go on after ``prune_after``.

    Returns:
        (C, 4, 4) refined poses and their (C,) mean (robust) squared residuals, m².
    """
    if prune_after is not None and (prune_keep is None or prune_keep < 1):
        raise ValueError(f"prune_after needs prune_keep >= 1, got {prune_keep!r}")
    poses = np.array(rest_T, dtype=float)
    points = np.asarray(points_gripper, float)
    count, n_points = len(poses), len(points)

    def evaluate(batch: np.ndarray, jacobian: bool):
        # q = R^T (P - t) for every candidate: (B, N, 3).
        object_p = (points[None] - batch[:, None, :3, 3]) @ batch[:, :3, :3]
        flat = object_p.reshape(-1, 3)
        if bounded:
            value, gradient = object_sdf.evaluate_bounded(flat, jacobian)
        elif jacobian:
            value, gradient = object_sdf.value_and_gradient(flat)
        else:
            value, gradient = object_sdf.value(flat), None
        jac = None if gradient is None else geometric_consistency_jacobian(gradient, flat)
        value, jac = huber_residual(value, jac, huber_m)
        residual = value.reshape(len(batch), n_points)
        return residual, None if jac is None else jac.reshape(len(batch), n_points, 6)

    residual, _ = evaluate(poses, jacobian=False)
    costs = np.mean(residual**2, axis=1)
    active = np.arange(count)
    for iteration in range(iterations):
        if prune_after is not None and iteration == prune_after and len(active) > prune_keep:
            best = np.argsort(costs, kind="stable")[:prune_keep]
            active = active[np.isin(active, best)]
        if len(active) == 0:
            break
        residual, jac = evaluate(poses[active], jacobian=True)
        jac_t = jac.transpose(0, 2, 1)
        hessian = jac_t @ jac
        lam = damping * np.trace(hessian, axis1=1, axis2=2) / 6 + 1e-12
        gradient = (jac_t @ residual[..., None])[..., 0]
        step = np.linalg.solve(hessian + lam[:, None, None] * np.eye(6), -gradient[..., None])[
            ..., 0
        ]
        candidates = poses[active] @ _exp_many(step)
        new_residual, _ = evaluate(candidates, jacobian=False)
        new_costs = np.mean(new_residual**2, axis=1)
        better = new_costs < costs[active]
        poses[active[better]] = candidates[better]
        costs[active[better]] = new_costs[better]
        keep = better & (np.linalg.norm(step, axis=1) >= 1e-7)
        active = active[keep]
    return poses, costs


def _exp_many(xi: np.ndarray) -> np.ndarray:
    """Pose3 exponential maps of (B, 6) (ω, v) (first-order translation: fine for small ICP
    steps), (B, 4, 4).
    """
    poses = np.tile(np.eye(4), (len(xi), 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(xi[:, :3]).as_matrix()
    poses[:, :3, 3] = xi[:, 3:]
    return poses


def t0_points(observation: Observation, max_points: int, rng: np.random.Generator) -> np.ndarray:
    """The t = 0 cloud P, gripper frame, that every estimator starts from: the tactile points, the
    camera's cloud moved into the gripper frame, then a random subset of ``max_points``.

    Returns:
        (N, 3) m, gripper frame.
    """
    points = observation.points_gripper
    if observation.vision_points_world is not None:
        gripper_T_world = invert_pose(observation.world_T_gripper)
        points = np.vstack(
            [points, transform_points(gripper_T_world, observation.vision_points_world)]
        )
    if len(points) > max_points:
        points = points[np.sort(rng.choice(len(points), max_points, replace=False))]
    return points


def initial_particles(
    scene: Scene,
    observation: Observation,
    rng: np.random.Generator,
    count: int,
    max_points: int,
    object_sdf_config: SdfConfig,
    config: ParticleConfig = ParticleConfig(),
    extra: list[np.ndarray] | None = None,
    tie_ratio: float | None = None,
    max_count: int | None = None,
):
    """What every estimator starts from (TacGraph, and the baselines, as the paper did): the
    object's SDF, the t = 0 cloud (:func:`t0_points`) and ``count`` rest-pose particles
    (:func:`initial_rest_poses`), drawing from ``rng`` in that order.

    Returns:
        The object SDF, the (N, 3) cloud (gripper frame, m), and the (rest pose, ICP cost)
        pairs, best first.
    """
    object_sdf = signed_distance_field(scene.object_mesh, object_sdf_config)
    points = t0_points(observation, max_points, rng)
    seeds = initial_rest_poses(
        scene.object_mesh, object_sdf, points, observation.gripper_gap_m, count, rng, config, extra,
        tie_ratio, max_count,
    )  # fmt: skip
    return object_sdf, points, seeds


def initial_rest_poses(
    object_mesh,
    object_sdf,
    points_gripper: np.ndarray,
    gap_m: float,
    count: int,
    rng: np.random.Generator,
    config: ParticleConfig = ParticleConfig(),
    extra: list[np.ndarray] | None = None,
    tie_ratio: float | None = None,
    max_count: int | None = None,
) -> list[tuple[np.ndarray, float]]:
    """Draws, refines and selects ``count`` rest-pose particles.

    Args:
        object_mesh: The object's mesh (object frame).
        object_sdf: Its SDF.
        points_gripper: (N, 3) observed points at t = 0, gripper frame.
        gap_m: Distance between the gels.
        count: How many particles to return.
        rng: Draws the face samples.
        config: The heuristic's settings.
        extra: Rest poses to include as candidates (e.g. a known prior); always kept.
        tie_ratio: Past ``count``, distinct candidates whose ICP cost is within this factor
            of the best one's are kept too, up to ``max_count`` in all (None: exactly
            ``count``). Where the touch leaves directions open, many candidates fit the
            cloud equally well, and their order by cost is the noise's.
        max_count: The most particles kept with ``tie_ratio``.

    Returns:
        ``count`` (or fewer, if not enough distinct ones exist; or more, up to
        ``max_count``, that tie with the best) (rest pose, ICP cost) pairs, best first.
    """
    left = points_gripper[points_gripper[:, 1] < 0]
    right = points_gripper[points_gripper[:, 1] >= 0]
    y_low = left[:, 1].min() if len(left) else -gap_m / 2
    y_high = right[:, 1].max() if len(right) else gap_m / 2
    width = y_high - y_low
    centroid_x = float(np.mean(points_gripper[:, 0]))
    vertices = np.asarray(object_mesh.vertices)

    directions = _closing_directions(object_mesh, vertices, width, rng, config)
    candidates = []
    angles = (np.arange(config.rotations) + 0.5) / config.rotations * np.pi - np.pi / 2
    tips = np.linspace(*config.tip_range_m, config.offsets)
    for direction in directions:
        base = _closing_frame(direction)
        for angle in angles:
            spin = Rotation.from_rotvec(angle * direction).as_matrix()
            object_R_gripper = spin @ base
            gripper_R_object = object_R_gripper.T
            rotated = vertices @ gripper_R_object.T
            t_y = 0.5 * (y_low + y_high) - 0.5 * (rotated[:, 1].max() + rotated[:, 1].min())
            t_x = centroid_x - 0.5 * (rotated[:, 0].max() + rotated[:, 0].min())
            for tip in tips:
                t_z = tip - rotated[:, 2].max()
                candidates.append(make_pose(gripper_R_object, [t_x, t_y, t_z]))

    extra = [np.asarray(pose, float) for pose in extra or []]
    if not candidates and not extra:
        return []
    limit = count if tie_ratio is None else max(count, max_count or count)
    refined_poses, refined_costs = [], []
    for starts, prune in ((candidates, config.icp_prune_after), (extra, None)):
        if starts:  # the extra poses on their own: never pruned
            poses, costs = icp_refine_many(
                np.stack(starts), points_gripper, object_sdf, config.icp_iterations,
                config.icp_damping, config.icp_huber_m, config.icp_bounded, prune, 2 * limit,
            )  # fmt: skip
            refined_poses += list(poses)
            refined_costs += list(costs)
    poses, costs = np.array(refined_poses), np.array(refined_costs)
    refined = [
        (pose, float(cost), index >= len(candidates))
        for index, (pose, cost) in enumerate(zip(poses, costs, strict=True))
    ]
    refined.sort(key=lambda item: (not item[2], item[1]))
    tied_cost = np.inf if tie_ratio is None else tie_ratio * float(np.min(costs))
    chosen: list[tuple[np.ndarray, float]] = []
    for pose, cost, _ in refined:
        if len(chosen) >= count and (len(chosen) >= limit or cost > tied_cost):
            break
        if not chosen or np.all(
            pose_distances_m(pose[None], np.stack([other for other, _ in chosen]))
            >= config.distinct_m
        ):
            chosen.append((pose, cost))
    chosen.sort(key=lambda item: item[1])
    return chosen


#: How particles are told apart: a radian of relative rotation counts as this many metres.
ROTATION_M_PER_RAD = 0.02


def _rotation_m(cos: np.ndarray) -> np.ndarray:
    """A relative rotation's angle, from its cosine, in :data:`ROTATION_M_PER_RAD` metres."""
    return ROTATION_M_PER_RAD * np.arccos(np.clip(cos, -1.0, 1.0))


def pose_distances_m(a_T: np.ndarray, b_T: np.ndarray) -> np.ndarray:
    """(A, B) distances, m, between (A, 4, 4) and (B, 4, 4) poses: the translations' distance
    plus the relative rotation's angle times 20 mm (how particles are told apart).
    """
    gap_m = np.linalg.norm(a_T[:, None, :3, 3] - b_T[None, :, :3, 3], axis=-1)
    cos = (np.einsum("aji,bji->ab", a_T[:, :3, :3], b_T[:, :3, :3]) - 1.0) / 2.0
    return gap_m + _rotation_m(cos)


def close_up_to_symmetry(rest_T: np.ndarray, symmetries: np.ndarray, limit_m: float) -> np.ndarray:
    """Which poses are within ``limit_m`` of each other by :func:`pose_distances_m`, up to
    the object's symmetries: ``close[i, j]`` when some ``S`` has ``d(T_i, T_j S) < limit_m``.

    The symmetries fix a point c of the object (its centre of mass), so ``T_j S`` puts c
    where ``T_j`` does, and a pair can only be close if ``T_i c`` and ``T_j c`` are within
    ``limit_m (1 + |c| / 20 mm)``; only those pairs are turned by every symmetry (all of
    them, for the cylinder's 256 symmetries and 96 particles, took 230 ms).

    Args:
        rest_T: (A, 4, 4) poses.
        symmetries: (S, 4, 4) object-frame transforms that fix a common point, identity
            included (``estimation.geometry.metrics.symmetry_group``).
        limit_m: The distance below which two poses are one.

    Returns:
        (A, A) bool.
    """
    if len(symmetries) == 1:  # the identity alone: the plain distances (4x cheaper)
        return pose_distances_m(rest_T, rest_T @ symmetries[0]) < limit_m
    count = len(rest_T)
    # A point every symmetry fixes: (I - R_S) c = t_S (least squares: the nearest to the
    # origin where they share an axis).
    lhs = (np.eye(3) - symmetries[:, :3, :3]).reshape(-1, 3)
    fixed_m = np.linalg.lstsq(lhs, symmetries[:, :3, 3].reshape(-1), rcond=None)[0]
    reach_m = limit_m * (1.0 + np.linalg.norm(fixed_m) / ROTATION_M_PER_RAD)
    anchor_m = rest_T[:, :3, :3] @ fixed_m + rest_T[:, :3, 3]
    i, j = np.nonzero(cdist(anchor_m, anchor_m) < reach_m)
    turned = rest_T[j][:, None] @ symmetries[None]  # (P, S, 4, 4)
    gap_m = np.linalg.norm(rest_T[i][:, None, :3, 3] - turned[..., :3, 3], axis=-1)
    cos = (np.einsum("pji,psji->ps", rest_T[i, :3, :3], turned[..., :3, :3]) - 1.0) / 2.0
    near = (gap_m + _rotation_m(cos) < limit_m).any(axis=1)
    close = np.zeros((count, count), dtype=bool)
    close[i[near], j[near]] = True
    return close


def _closing_directions(mesh, vertices, width, rng, config) -> list[np.ndarray]:
    """Distinct object-frame directions d (gripper +y) whose width matches the observed one:
    face normals first (pads flat on faces), then directions perpendicular to the insertion
    axis, the closest widths first (pads on edges or corners). Face normals that do not
    match are the last resort.

    The perpendicular directions are tried even where a face normal matches: the width is
    the gel's, within ``width_tolerance_m``, and an edge grasp can match a face by chance.
    The rectangle (30 x 20 mm) held across two edges, its closing axis 17° off the 20 mm
    side, is 27.9 mm wide, within 3 mm of its 30 mm side: from the face normals alone every
    particle was 60-100° off, and TacGraph ended 13-18 mm off (seeds 88, 111, 132 and 182
    of 200, on both rectangles). With them, 200 oracle episodes (seeds 0-199): rectangle
    final ADD 1.01 → 0.73 mm, slanted rectangle 2.49 → 2.33 mm, both with none of those four
    left. Without a matching face normal (a quarter cylinder held across its two arc edges,
    45 mm apart, had none within 25° of its closing axis), they are the only candidates.
    """
    faces = rng.choice(len(mesh.faces), size=256, p=mesh.area_faces / mesh.area_faces.sum())
    normals = np.vstack([mesh.face_normals[faces], -mesh.face_normals[faces]])
    chosen, fallback = _distinct_matches(normals, vertices, width, config)
    mismatch_m = _width_mismatch_m(_PLANAR_DIRECTIONS, vertices, width)
    closest_first = _PLANAR_DIRECTIONS[np.argsort(mismatch_m, kind="stable")]
    chosen, _ = _distinct_matches(closest_first, vertices, width, config, chosen)
    return chosen if chosen else fallback[: config.directions]


def _width_mismatch_m(directions: np.ndarray, vertices: np.ndarray, width: float) -> np.ndarray:
    """(D,) m, |the object's extent along each of the (D, 3) directions - ``width``|."""
    return np.abs(np.ptp(vertices @ directions.T, axis=0) - width)


def _distinct_matches(directions, vertices, width, config, chosen=None):
    """In order, the directions whose width matches (after those already ``chosen``) and
    those whose width does not, each list 5° apart, until ``config.directions`` match.
    """
    matches = _width_mismatch_m(directions, vertices, width) <= config.width_tolerance_m
    chosen = [] if chosen is None else list(chosen)
    unmatched: list[np.ndarray] = []
    for direction, match in zip(directions, matches, strict=True):
        if len(chosen) >= config.directions:
            break
        pool = chosen if match else unmatched
        if all(np.dot(direction, other) < np.cos(np.deg2rad(5.0)) for other in pool):
            pool.append(direction)
    return chosen, unmatched


# Directions perpendicular to the insertion axis, 1° apart: how a peg is held to be inserted
# (and how the world grasps it: tacgraph_gym.sim.grasp_sampler).
_PLANAR_DIRECTIONS = np.column_stack(
    [np.cos(np.deg2rad(np.arange(360.0))), np.sin(np.deg2rad(np.arange(360.0))), np.zeros(360)]
)


def _closing_frame(direction: np.ndarray) -> np.ndarray:
    """object_R_gripper with gripper +y along ``direction`` and +z near object -z."""
    z_nominal = np.array([0.0, 0.0, -1.0])
    z_axis = z_nominal - np.dot(z_nominal, direction) * direction
    if np.linalg.norm(z_axis) < 1e-6:
        z_axis = np.array([1.0, 0.0, 0.0]) - direction[0] * direction
    z_axis /= np.linalg.norm(z_axis)
    x_axis = np.cross(direction, z_axis)
    return np.column_stack([x_axis, direction, z_axis])
