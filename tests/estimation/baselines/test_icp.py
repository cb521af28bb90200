"""The ICP baseline: it registers the t = 0 cloud and keeps that rest pose."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.baselines.icp import Icp, IcpConfig
from estimation.baselines.scope import ScopeConfig
from estimation.geometry.metrics import add_m, surface_points, symmetry_group
from estimation.geometry.sdf import SdfConfig, signed_distance_field
from estimation.geometry.se3 import transform_points
from estimation.interface import Observation
from estimation.registry import make_estimator


def test_icp_recovers_a_known_transform(wrench):
    """A cloud all over the wrench, placed by a known rest pose: ICP finds that pose."""
    scene, frames, observations = wrench
    truth = frames[0].truth.gripper_T_object_rest
    cloud = transform_points(truth, surface_points(scene.object_mesh, 600, seed=3))
    base = observations[0]
    observation = Observation(
        base.world_T_gripper, cloud, base.in_hand_T, np.zeros(6), False, base.gripper_gap_m
    )
    estimate = Icp().reset(scene, observation, np.random.default_rng(0))
    points = surface_points(scene.object_mesh)
    # The wrench maps onto itself under a half turn: either pose fits the cloud exactly, and
    # which one ICP lands on is decided by floating-point rounding, so the error is measured
    # up to the wrench's symmetries.
    symmetries = symmetry_group(scene.object_mesh)
    assert len(symmetries) > 1
    assert add_m(points, estimate.gripper_T_object_rest, truth, symmetries) < 0.3e-3
    assert estimate.trusted and estimate.contact_point_world is None
    weights = [particle.weight for particle in estimate.particles]
    assert np.isclose(sum(weights), 1.0) and weights[0] == max(weights)
    assert np.all(np.linalg.eigvalsh(estimate.rest_covariance) > 0)


def test_icp_keeps_its_rest_pose_and_labels_the_closest_object_point(wrench, run_estimator):
    scene, frames, observations = wrench
    estimates = run_estimator(Icp(), scene, observations)
    object_sdf = signed_distance_field(scene.object_mesh, SdfConfig(voxel_m=5e-4))
    fit = object_sdf.value(
        transform_points(
            np.linalg.inv(estimates[0].gripper_T_object_rest), observations[0].points_gripper
        )
    )
    assert np.median(np.abs(fit)) < 0.5e-3  # geometric consistency with the t = 0 cloud
    for estimate, observation in zip(estimates[1:], observations[1:], strict=True):
        np.testing.assert_array_equal(
            estimate.gripper_T_object_rest, estimates[0].gripper_T_object_rest
        )
        assert observation.in_contact
        # On the object surface, and carrying the measured force in the world frame.
        object_p = transform_points(
            np.linalg.inv(estimate.world_T_object), estimate.contact_point_world[None]
        )
        assert abs(scene.object_mesh.nearest.signed_distance(object_p)[0]) < 1e-6
        force = observation.world_T_gripper[:3, :3] @ observation.grasp_wrench[:3]
        np.testing.assert_allclose(estimate.contact_force_world, force)


def test_icp_is_deterministic_by_seed(wrench, run_estimator):
    scene, _, observations = wrench
    first = run_estimator(Icp(), scene, observations[:2], seed=5)[-1]
    second = run_estimator(Icp(), scene, observations[:2], seed=5)[-1]
    np.testing.assert_array_equal(first.world_T_object, second.world_T_object)
    np.testing.assert_array_equal(first.contact_point_world, second.contact_point_world)


def test_registry_builds_icp():
    assert isinstance(make_estimator("icp"), Icp)


def test_bad_configs_are_refused():
    for build, message in [
        (lambda: IcpConfig(particles=0), "particles"),
        (lambda: Icp(config=ScopeConfig()), "IcpConfig"),
    ]:
        with pytest.raises(ValueError, match=message):
            build()


def test_bench_rows_of_a_baseline_use_its_own_particles():
    from policies.bench import bench_estimator

    rows = bench_estimator("icp", object_name="rectangle", steps=(3,), episodes=1)
    assert [(row["estimator"], row["steps"]) for row in rows] == [("icp", 3)]
    row = rows[0]
    assert 1 <= row["particles"] <= IcpConfig().particles  # the distinct ones it kept
    assert 0 < row["update_ms_median"] <= row["update_ms_p95"] and row["init_ms_median"] > 0
