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
from typing import NamedTuple

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from estimation.config_checks import check_fields
from estimation.factors.kernels import geometric_consistency_jacobian
from estimation.factors.residuals import huber_residual
from estimation.geometry.sdf import SdfConfig, SignedDistanceField, signed_distance_field
from estimation.geometry.se3 import invert_pose, make_pose, transform_points
from estimation.interface import Observation, Scene
from estimation.tacgraph.icp_kernel import icp_normal_equations as fused_icp
from estimation.validate import check_int


@dataclass(frozen=True)
class ParticleConfig:
    """How the initial rest-pose particles are drawn. Lengths in m, angles in rad.

    Attributes:
        directions: Closing-axis candidates (distinct face normals) to try. Curved faces
            match the observed width along many normals, so a few would miss the grasp.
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
        icp_prune: Prune the ICP: after ``icp_prune_after`` steps only the 2 × (particles
            asked for) lowest-cost candidates go on (see :func:`icp_refine_many`).
        icp_prune_after: The ICP steps before ``icp_prune`` prunes.

    Raises:
        ValueError: For a negative or non-integer ``icp_prune_after``.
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
    icp_prune: bool = False
    icp_prune_after: int = 4

    def __post_init__(self):
        check_fields(self)  # every field's type (estimation.config_checks)
        check_int("icp_prune_after", self.icp_prune_after, 0)


class InitialParticles(NamedTuple):
    """What :func:`initial_particles` returns.

    Attributes:
        object_sdf: The object's SDF (object frame).
        points_gripper: (N, 3) m, the t = 0 cloud, gripper frame.
        seeds: (rest pose (4, 4), ICP cost m²) pairs, best first.
    """

    object_sdf: SignedDistanceField
    points_gripper: np.ndarray
    seeds: list[tuple[np.ndarray, float]]


def icp_refine(
    rest_T: np.ndarray,
    points_gripper: np.ndarray,
    object_sdf: SignedDistanceField,
    iterations: int,
    damping: float,
    huber_m: float = 0.0,
) -> tuple[np.ndarray, float]:
    """Point-to-surface ICP: damped Gauss-Newton on Σ_i SDF(o_r⁻¹ P_i)².

    Residuals beyond ``huber_m`` (m) are Huber-weighted, so stray points do not drag the fit.

    Returns:
        The refined (4, 4) rest pose and its mean (robust) squared residual, m².
    """
    poses, costs = icp_refine_many(
        np.asarray(rest_T, float)[None], points_gripper, object_sdf, iterations, damping, huber_m
    )
    return poses[0], float(costs[0])


def icp_refine_many(
    rest_T: np.ndarray,
    points_gripper: np.ndarray,
    object_sdf: SignedDistanceField,
    iterations: int,
    damping: float,
    huber_m: float = 0.0,
    bounded: bool = False,
    prune_after: int | None = None,
    prune_keep: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`icp_refine` of C candidate poses at once.

    Every candidate's points go to the SDF in one call, and the 6 x 6 systems are solved
    together, as one candidate at a time would spend most of its time in per-call overhead.
    A candidate stops at its first step that does not lower its cost.

    Args:
        rest_T: (C, 4, 4) starting rest poses.
        points_gripper: (N, 3) observed points, gripper frame, m.
        object_sdf: The object's SDF (object frame).
        iterations: Damped Gauss-Newton steps at most.
        damping: Levenberg damping, relative to the Gauss-Newton matrix's trace.
        huber_m: Huber threshold of the residuals, m (0: plain least squares).
        bounded: Off the object's grid, use the SDF's cheap upper bound
            (:meth:`~estimation.geometry.sdf.SignedDistanceField.evaluate_bounded`), not the exact
            distance: such points are 10 mm or more from the object, deep in the Huber
            loss's linear part. On a grid SDF this path runs as one compiled kernel
            (:mod:`estimation.tacgraph.icp_kernel`), the same costs and steps to rounding.
        prune_after: After this many steps only the ``prune_keep`` lowest-cost candidates
            go on; the others keep the pose and cost they reached. Not given, all go on. A
            few steps already sort the candidates: the best at the end are among the best
            after four.
        prune_keep: How many go on after ``prune_after``.

    Returns:
        (C, 4, 4) refined poses and their (C,) mean (robust) squared residuals, m².

    Raises:
        ValueError: For ``prune_after`` without a ``prune_keep`` of at least 1.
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

    def cost_and_system(batch: np.ndarray, jacobian: bool):
        # The (B,) costs, and the (B, 6, 6) Gauss-Newton matrices and (B, 6) gradients.
        if fused is not None:
            cost = np.empty(len(batch))
            size = len(batch) if jacobian else 0
            hessian, gradient = np.empty((size, 6, 6)), np.empty((size, 6))
            fused_icp(fused, batch, points, huber_m, jacobian, cost, hessian, gradient)
            return cost, hessian, gradient
        residual, jac = evaluate(batch, jacobian)
        cost = np.mean(residual**2, axis=1)
        if not jacobian:
            return cost, None, None
        jac_t = jac.transpose(0, 2, 1)
        return cost, jac_t @ jac, (jac_t @ residual[..., None])[..., 0]

    # The bounded lookup of a grid SDF runs fused with the rest, compiled (icp_kernel). The
    # kernel gives a pose's system with its cost for little more than the cost alone, so it
    # is computed with every trial's: the poses that go on (each a trial that was taken)
    # then need no pass of their own.
    fused = tuple(object_sdf.kernel_arrays()) if bounded and _has_grid(object_sdf) else None
    costs, hessians, gradients = cost_and_system(np.ascontiguousarray(poses), fused is not None)
    # Poses whose stored system is not theirs: the trials just before the pruning are costed
    # alone, and only the candidates that go on get their systems after it.
    stale = np.zeros(count, dtype=bool)
    active = np.arange(count)

    def prunes_at(iteration: int) -> bool:
        return prune_keep is not None and iteration == prune_after and len(active) > prune_keep

    for iteration in range(iterations):
        if prunes_at(iteration):
            best = np.argsort(costs, kind="stable")[:prune_keep]
            active = active[np.isin(active, best)]
        if len(active) == 0:
            break
        if fused is not None:
            assert hessians is not None and gradients is not None
            redo = active[stale[active]]
            if len(redo):
                _, hessians[redo], gradients[redo] = cost_and_system(poses[redo], True)
                stale[redo] = False
            hessian, gradient = hessians[active], gradients[active]
        else:
            _, hessian, gradient = cost_and_system(poses[active], jacobian=True)
        assert hessian is not None and gradient is not None
        lam = damping * np.trace(hessian, axis1=1, axis2=2) / 6 + 1e-12
        step = np.linalg.solve(hessian + lam[:, None, None] * np.eye(6), -gradient[..., None])[
            ..., 0
        ]
        candidates = poses[active] @ _exp_many(step)
        with_system = fused is not None and not prunes_at(iteration + 1)
        new_costs, new_hessians, new_gradients = cost_and_system(candidates, with_system)
        better = new_costs < costs[active]
        poses[active[better]] = candidates[better]
        costs[active[better]] = new_costs[better]
        if with_system:
            assert hessians is not None and gradients is not None
            assert new_hessians is not None and new_gradients is not None
            hessians[active[better]] = new_hessians[better]
            gradients[active[better]] = new_gradients[better]
        elif fused is not None:
            stale[active[better]] = True
        keep = better & (np.linalg.norm(step, axis=1) >= 1e-7)
        active = active[keep]
    return poses, costs


def _has_grid(object_sdf: SignedDistanceField) -> bool:
    """Whether the SDF is a grid (whose bounded lookup the fused kernel inlines)."""
    return isinstance(object_sdf, SignedDistanceField)


def _exp_many(xi: np.ndarray) -> np.ndarray:
    """(B, 4, 4) Pose3 exponential maps of (B, 6) tangents (ω rad, v m).

    The translation is first order, which is fine for small ICP steps.
    """
    poses = np.tile(np.eye(4), (len(xi), 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(xi[:, :3]).as_matrix()
    poses[:, :3, 3] = xi[:, 3:]
    return poses


def t0_points(observation: Observation, max_points: int, rng: np.random.Generator) -> np.ndarray:
    """The t = 0 cloud P that every estimator starts from.

    The tactile points, then the camera's cloud moved into the gripper frame; of more than
    ``max_points``, a random subset drawn from ``rng``.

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
) -> InitialParticles:
    """What every estimator starts from: TacGraph, and the baselines, as the paper did.

    The object's SDF, the t = 0 cloud (:func:`t0_points`) and ``count`` rest-pose particles
    (:func:`initial_rest_poses`, which describes the other arguments), drawing from ``rng``
    in that order.
    """
    object_sdf = signed_distance_field(scene.object_mesh, object_sdf_config)
    points = t0_points(observation, max_points, rng)
    seeds = initial_rest_poses(
        scene.object_mesh, object_sdf, points, observation.gripper_gap_m, count, rng, config, extra,
        tie_ratio, max_count,
    )  # fmt: skip
    return InitialParticles(object_sdf, points, seeds)


def initial_rest_poses(
    object_mesh: trimesh.Trimesh,
    object_sdf: SignedDistanceField,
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
            of the best one's are kept too, up to ``max_count`` in all; not given, exactly
            ``count``. Where the touch leaves directions open, many candidates fit the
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
        spins = Rotation.from_rotvec(angles[:, None] * direction[None]).as_matrix()
        for spin in spins:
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
    prune_after = config.icp_prune_after if config.icp_prune else None
    for starts, prune in ((candidates, prune_after), (extra, None)):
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
    """(A, B) distances, m, between (A, 4, 4) and (B, 4, 4) poses, as particles are told apart.

    The translations' distance plus the relative rotation's angle in
    :data:`ROTATION_M_PER_RAD` metres.
    """
    gap_m = np.linalg.norm(a_T[:, None, :3, 3] - b_T[None, :, :3, 3], axis=-1)
    cos = (np.einsum("aji,bji->ab", a_T[:, :3, :3], b_T[:, :3, :3]) - 1.0) / 2.0
    return gap_m + _rotation_m(cos)


def _closing_directions(
    mesh: trimesh.Trimesh,
    vertices: np.ndarray,
    width: float,
    rng: np.random.Generator,
    config: ParticleConfig,
) -> list[np.ndarray]:
    """Distinct object-frame directions d (gripper +y) whose width matches the observed one.

    Face normals first (pads flat on faces), then directions perpendicular to the insertion
    axis, the closest widths first (pads on edges or corners). Face normals that do not
    match are the last resort.

    The perpendicular directions are tried even where a face normal matches: the width is
    the gel's, within ``width_tolerance_m``, and an edge grasp can match a face by chance (a
    30 x 20 mm box held across two edges, its closing axis 17° off the 20 mm side, is 27.9 mm
    wide). Where no face normal matches (a quarter cylinder held across its two arc edges),
    they are the only candidates.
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


def _distinct_matches(
    directions: np.ndarray,
    vertices: np.ndarray,
    width: float,
    config: ParticleConfig,
    chosen: list[np.ndarray] | None = None,
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The directions whose width matches, and those whose width does not, each 5° apart.

    In order, after those already ``chosen``, until ``config.directions`` match.
    """
    matches = _width_mismatch_m(directions, vertices, width) <= config.width_tolerance_m
    chosen = [] if chosen is None else list(chosen)
    unmatched: list[np.ndarray] = []
    cos_5 = np.cos(np.deg2rad(5.0))
    # Each pool also as the rows of an array, for one product a direction. Directions 1°
    # apart meet the 5° limit exactly, where rounding decides: there the pairs' own dot
    # products decide, as they always did.
    rows = {True: np.zeros((len(chosen) + len(directions), 3)), False: np.zeros_like(directions)}
    for index, direction in enumerate(chosen):
        rows[True][index] = direction
    for direction, match in zip(directions, matches, strict=True):
        if len(chosen) >= config.directions:
            break
        pool = chosen if match else unmatched
        nearest = float(np.max(rows[bool(match)][: len(pool)] @ direction)) if pool else -1.0
        if abs(nearest - cos_5) < 1e-9:
            distinct = all(np.dot(direction, other) < cos_5 for other in pool)
        else:
            distinct = nearest < cos_5
        if distinct:
            rows[bool(match)][len(pool)] = direction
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
