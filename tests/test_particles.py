"""The rest-pose particles: ICP recovers a known pose, the batched ICP is the one-at-a-time ICP,
and the heuristic puts a particle near the truth on a real grasp."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.interface import Scene
from estimation.metrics import add_m, surface_points, symmetry_group
from estimation.particles import icp_refine, icp_refine_many
from estimation.sdf import SdfConfig, signed_distance_field
from estimation.se3 import pose_from_rotvec
from estimation.tacgraph import TacGraph
from policies.evaluate import EvaluationConfig, episode_rngs
from tacgraph_gym.objects import load_object
from tacgraph_gym.tactile_source import OracleTactileSource
from tacgraph_gym.world import TactileWorld


@pytest.fixture(scope="module")
def wrench():
    mesh = load_object("wrench").mesh
    return mesh, signed_distance_field(mesh, SdfConfig(voxel_m=5e-4))


def _cloud(mesh, rest_T, count=300, seed=0):
    """Points all over the mesh placed by ``rest_T`` (gripper frame)."""
    object_p = np.asarray(mesh.sample(count, seed=seed))
    return object_p @ rest_T[:3, :3].T + rest_T[:3, 3]


def test_icp_recovers_a_known_pose_from_a_nearby_start(wrench):
    mesh, sdf = wrench
    truth = pose_from_rotvec([0.3, -0.2, 0.1], [0.004, -0.002, 0.03])
    start = truth @ pose_from_rotvec([0.04, -0.03, 0.02], [0.002, 0.001, -0.002])
    pose, cost = icp_refine(start, _cloud(mesh, truth), sdf, 30, 1e-3)
    points = surface_points(mesh)
    assert add_m(points, pose, truth) < 1e-4 < add_m(points, start, truth)
    assert cost < 1e-9


def test_batched_icp_is_the_one_at_a_time_icp(wrench):
    mesh, sdf = wrench
    truth = pose_from_rotvec([0.3, -0.2, 0.1], [0.004, -0.002, 0.03])
    points = _cloud(mesh, truth)
    rng = np.random.default_rng(1)
    starts = np.stack(
        [truth @ pose_from_rotvec(rng.normal(0, 0.1, 3), rng.normal(0, 0.004, 3)) for _ in range(6)]
    )
    poses, costs = icp_refine_many(starts, points, sdf, 12, 1e-3, 1.5e-3)
    for start, pose, cost in zip(starts, poses, costs, strict=True):
        alone, alone_cost = icp_refine(start, points, sdf, 12, 1e-3, 1.5e-3)
        np.testing.assert_allclose(pose, alone, atol=1e-12)
        assert cost == pytest.approx(alone_cost, rel=1e-12)
    assert len({round(float(c), 14) for c in costs}) > 1  # the starts did not all converge alike


def test_the_heuristic_puts_a_particle_near_a_curved_grasp():
    # The evaluation's quarter_cylinder episode 9: with 8 closing directions (the old default)
    # the nearest of the 16 particles was 23 mm off and TacGraph ended there; with 16, 4.6 mm.
    name, seed = "quarter_cylinder", 9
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
    assert len(adds) == config.particles * config.oversample
    assert min(adds) < 0.01


def test_pose_distances_count_translation_and_rotation_at_20_mm_a_radian():
    from estimation.particles import pose_distances_m
    from estimation.se3 import make_pose

    turned = pose_from_rotvec([0.0, 0.0, np.pi / 2], [0.0, 0.0, 0.0])
    moved = make_pose(np.eye(3), [0.003, 0.004, 0.0])
    both = make_pose(turned[:3, :3], [0.003, 0.004, 0.0])
    distances = pose_distances_m(np.stack([np.eye(4), turned]), np.stack([moved, both]))
    np.testing.assert_allclose(
        distances,
        [[0.005, 0.005 + 0.02 * np.pi / 2], [0.005 + 0.02 * np.pi / 2, 0.005]],
        atol=1e-12,
    )
