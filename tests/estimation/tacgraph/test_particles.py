"""The rest-pose particles: ICP recovers a known pose, the batched ICP is the one-at-a-time ICP,
and the heuristic puts a particle near the truth on a real grasp."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from estimation.geometry.metrics import add_m, surface_points, symmetry_group
from estimation.geometry.sdf import SdfConfig, signed_distance_field
from estimation.geometry.se3 import pose_from_rotvec
from estimation.interface import Scene
from estimation.tacgraph.estimator import TacGraph
from estimation.tacgraph.particles import icp_refine, icp_refine_many
from policies.evaluation.config import EvaluationConfig
from policies.evaluation.runner import episode_rngs
from tacgraph_gym.sim.objects import load_object
from tacgraph_gym.sim.world import TactileWorld
from tacgraph_gym.tactile.oracle import OracleTactileSource


@pytest.fixture(scope="module")
def wrench():
    mesh = load_object("wrench").mesh
    return mesh, signed_distance_field(mesh, SdfConfig(voxel_m=5e-4))


def _cloud(mesh, rest_T, count=300, seed=0):
    """Points all over the mesh placed by ``rest_T`` (gripper frame)."""
    object_p = np.asarray(mesh.sample(count, seed=seed))
    return object_p @ rest_T[:3, :3].T + rest_T[:3, 3]


TRUTH = pose_from_rotvec([0.3, -0.2, 0.1], [0.004, -0.002, 0.03])


def _starts_about_truth(seed: int, count: int, rotation_rad: float, translation_m: float):
    """(count, 4, 4) poses about TRUTH, Gaussian per axis."""
    rng = np.random.default_rng(seed)
    return np.stack(
        [
            TRUTH
            @ pose_from_rotvec(rng.normal(0, rotation_rad, 3), rng.normal(0, translation_m, 3))
            for _ in range(count)
        ]
    )


def test_icp_recovers_a_known_pose_from_a_nearby_start(wrench):
    mesh, sdf = wrench
    truth = TRUTH
    start = truth @ pose_from_rotvec([0.04, -0.03, 0.02], [0.002, 0.001, -0.002])
    pose, cost = icp_refine(start, _cloud(mesh, truth), sdf, 30, 1e-3)
    points = surface_points(mesh)
    assert add_m(points, pose, truth) < 1e-4 < add_m(points, start, truth)
    assert cost < 1e-9


def test_batched_icp_is_the_one_at_a_time_icp(wrench):
    mesh, sdf = wrench
    points = _cloud(mesh, TRUTH)
    starts = _starts_about_truth(1, 6, 0.1, 0.004)
    poses, costs = icp_refine_many(starts, points, sdf, 12, 1e-3, 1.5e-3)
    for start, pose, cost in zip(starts, poses, costs, strict=True):
        alone, alone_cost = icp_refine(start, points, sdf, 12, 1e-3, 1.5e-3)
        np.testing.assert_allclose(pose, alone, atol=1e-12)
        assert cost == pytest.approx(alone_cost, rel=1e-12)
    assert len({round(float(c), 14) for c in costs}) > 1  # the starts did not all converge alike


@pytest.mark.parametrize("bounded", [False, True])
def test_pruned_icp_finishes_the_best_candidates_as_the_unpruned_one(wrench, bounded):
    """Bit for bit; bounded, the compiled kernel's path, whose trials just before the
    pruning are costed alone and the candidates that go on get their systems after it."""
    mesh, sdf = wrench
    points = _cloud(mesh, TRUTH)
    starts = _starts_about_truth(2, 40, 0.3, 0.01)
    full_poses, full_costs = icp_refine_many(starts, points, sdf, 12, 1e-3, 1.5e-3, bounded)
    four_poses, four_costs = icp_refine_many(starts, points, sdf, 4, 1e-3, 1.5e-3, bounded)
    poses, costs = icp_refine_many(starts, points, sdf, 12, 1e-3, 1.5e-3, bounded, 4, 10)
    going_on = np.argsort(four_costs, kind="stable")[:10]
    stopped = np.setdiff1d(np.arange(40), going_on)
    np.testing.assert_array_equal(poses[going_on], full_poses[going_on])
    np.testing.assert_array_equal(costs[going_on], full_costs[going_on])
    np.testing.assert_array_equal(poses[stopped], four_poses[stopped])
    assert np.any(full_costs[stopped] < four_costs[stopped])  # pruning did stop some
    assert costs[going_on].max() <= costs[stopped].min()
    with pytest.raises(ValueError, match="prune_keep"):
        icp_refine_many(starts, points, sdf, 12, 1e-3, 1.5e-3, False, 4)


def test_bounded_icp_fits_as_often_from_far_starts(wrench):
    """Starts up to a few cm off put points off the object's grid: with the grid's bound in
    place of the exact distance there, ICP finds the true pose from as many of them."""
    mesh, sdf = wrench
    points = _cloud(mesh, TRUTH)
    starts = _starts_about_truth(3, 60, 0.05, 0.02)
    lower_m, upper_m = sdf.bounds_m
    object_p = (points[None] - starts[:, None, :3, 3]) @ starts[:, :3, :3]
    assert np.any((object_p < lower_m) | (object_p > upper_m))  # some points off the grid
    samples = surface_points(mesh)
    found = []
    for bounded in (False, True):
        poses, _ = icp_refine_many(starts, points, sdf, 12, 1e-3, 1.5e-3, bounded)
        found.append(sum(add_m(samples, pose, TRUTH) < 2e-4 for pose in poses))
    assert found[0] >= 10 and found[1] >= found[0] - 2, found


def test_the_fused_bounded_icp_is_the_numpy_one(wrench, monkeypatch):
    """The compiled kernel accumulates the same costs and systems as the numpy arrays do."""
    import estimation.tacgraph.particles as particles
    from estimation.factors.kernels import geometric_consistency_jacobian
    from estimation.factors.residuals import huber_residual
    from estimation.tacgraph.icp_kernel import icp_normal_equations

    mesh, sdf = wrench
    points = _cloud(mesh, TRUTH)
    starts = _starts_about_truth(4, 40, 0.05, 0.02)  # some points off the grid
    count = len(starts)
    cost, hessian, gradient = np.empty(count), np.empty((count, 6, 6)), np.empty((count, 6))
    grid = tuple(sdf.kernel_arrays())
    icp_normal_equations(grid, starts, points, 1.5e-3, True, cost, hessian, gradient)
    object_p = ((points[None] - starts[:, None, :3, 3]) @ starts[:, :3, :3]).reshape(-1, 3)
    value, sdf_gradient = sdf.evaluate_bounded(np.ascontiguousarray(object_p))
    jacobian = geometric_consistency_jacobian(sdf_gradient, object_p)
    value, jacobian = huber_residual(value, jacobian, 1.5e-3)
    residual, jacobian = value.reshape(count, -1), jacobian.reshape(count, -1, 6)
    np.testing.assert_allclose(cost, np.mean(residual**2, axis=1), rtol=1e-10)
    jac_t = jacobian.transpose(0, 2, 1)
    np.testing.assert_allclose(hessian, jac_t @ jacobian, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(gradient, (jac_t @ residual[..., None])[..., 0], atol=1e-12)
    costs_only = np.empty(count)
    icp_normal_equations(grid, starts, points, 1.5e-3, False, costs_only, hessian[:0], gradient[:0])
    np.testing.assert_array_equal(costs_only, cost)
    # And the whole refinement, against the numpy path.
    fused_poses, fused_costs = icp_refine_many(starts, points, sdf, 12, 1e-3, 1.5e-3, True, 4, 10)
    monkeypatch.setattr(particles, "_has_grid", lambda sdf: False)
    poses, costs = icp_refine_many(starts, points, sdf, 12, 1e-3, 1.5e-3, True, 4, 10)
    np.testing.assert_allclose(fused_poses, poses, atol=1e-10)
    np.testing.assert_allclose(fused_costs, costs, rtol=1e-8)


@pytest.mark.parametrize(
    ("name", "seed", "within_m"),
    [
        ("quarter_cylinder", 9, 0.01),
        ("quarter_cylinder", 34, 0.004),
        ("rectangle", 88, 0.005),
        ("rectangle", 111, 0.005),
        ("slanted_rectangle", 132, 0.005),
    ],
)
def test_the_heuristic_puts_a_particle_near_a_curved_or_edge_grasp(name, seed, within_m):
    """Evaluation episodes (their generators keyed by the scripted policy, as evaluations
    keyed them when the episodes were picked) whose grasps only the closing-direction
    heuristic covers: one of
    the initial particles lies within ``within_m`` of the true rest pose, since TacGraph
    ends in the basin of its nearest particle. Quarter cylinder 9: its curved faces match
    the observed width along many normals, and it takes the 16 closing directions to put a
    particle near the truth. Quarter cylinder 34 is held across its two arc edges, so no face
    normal matches the width; a direction perpendicular to the insertion axis does. The
    rectangles are held across edges whose width matches a face's by chance: the face
    normals alone give only wrong candidates, and the perpendicular directions the right
    one. Each threshold leaves a margin above the distance the heuristic gives on that
    episode and stays well below the error of a grasp it misses."""
    config = EvaluationConfig(objects=(name,))
    sensor_rng, estimator_rng = episode_rngs(
        seed, name, "tacgraph", "tactile", "oracle", "scripted"
    )
    with TactileWorld(config.world_config(name, "tactile")) as world:
        frame = world.reset(seed=seed)
        scene = Scene(world.object.mesh, world.environment.mesh)
    observation = OracleTactileSource(config.oracle_noise).observe(frame, sensor_rng)
    estimate = TacGraph().reset(scene, observation, estimator_rng)
    truth = frame.truth.gripper_T_object_rest
    points, symmetries = surface_points(scene.object_mesh), symmetry_group(scene.object_mesh)
    adds = [add_m(points, p.gripper_T_object_rest, truth, symmetries) for p in estimate.particles]
    config = TacGraph().config
    assert len(adds) >= config.particles * config.oversample
    assert min(adds) < within_m, min(adds)


def test_pose_distances_count_translation_and_rotation_at_20_mm_a_radian():
    from estimation.geometry.se3 import make_pose
    from estimation.tacgraph.particles import pose_distances_m

    turned = pose_from_rotvec([0.0, 0.0, np.pi / 2], [0.0, 0.0, 0.0])
    moved = make_pose(np.eye(3), [0.003, 0.004, 0.0])
    both = make_pose(turned[:3, :3], [0.003, 0.004, 0.0])
    distances = pose_distances_m(np.stack([np.eye(4), turned]), np.stack([moved, both]))
    np.testing.assert_allclose(
        distances,
        [[0.005, 0.005 + 0.02 * np.pi / 2], [0.005 + 0.02 * np.pi / 2, 0.005]],
        atol=1e-12,
    )


@pytest.mark.parametrize("prune", [-1, 2.5, True])
def test_a_bad_prune_step_is_refused(prune):
    from estimation.tacgraph.particles import ParticleConfig

    with pytest.raises(ValueError, match="icp_prune_after"):
        ParticleConfig(icp_prune_after=prune)


def test_closing_directions_cover_an_edge_grasp_that_matches_a_face_by_chance():
    """A 30 x 20 mm box held across two edges, its closing axis 17° off the 20 mm side's
    normal, is 27.9 mm wide: within the tolerance of its 30 mm side. The face normal comes
    first, and a direction perpendicular to the insertion axis within 5° of the true
    closing axis (or a symmetric one) is a candidate too: the face normals alone hold none,
    and TacGraph would then end in a wrong basin on such grasps."""
    from estimation.tacgraph.particles import ParticleConfig, _closing_directions

    mesh = trimesh.creation.box(extents=(0.030, 0.020, 0.075))
    axis = np.array([np.sin(np.deg2rad(17.0)), np.cos(np.deg2rad(17.0)), 0.0])
    width = float(np.ptp(mesh.vertices @ axis))
    assert abs(width - 0.0279) < 1e-4
    directions = np.array(
        _closing_directions(mesh, mesh.vertices, width, np.random.default_rng(0), ParticleConfig())
    )
    assert abs(directions[0][0]) > 0.999  # the 30 mm side's normal, first
    mirrored = axis * np.array([[1, 1, 1], [-1, 1, 1], [1, -1, 1], [-1, -1, 1]])
    assert np.max(np.abs(directions @ mirrored.T)) > np.cos(np.deg2rad(5.0))
    assert len(directions) <= ParticleConfig().directions
    assert np.all(np.abs(directions[1:, 2]) < 1e-9)  # perpendicular to the insertion axis


def test_closing_directions_stop_at_the_limit_when_face_normals_fill_it():
    """The cylinder's side normals match its diameter along every direction perpendicular to
    its axis: the face normals fill the limit, and no perpendicular direction is added past
    it in any draw of the face samples: the limit bounds the ICP candidates, and so the
    initialisation's time."""
    from estimation.tacgraph.particles import ParticleConfig, _closing_directions

    mesh = load_object("cylinder").mesh
    config = ParticleConfig()
    counts = [
        len(_closing_directions(mesh, mesh.vertices, 0.0252, np.random.default_rng(s), config))
        for s in range(10)
    ]
    assert counts == [config.directions] * 10
