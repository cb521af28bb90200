"""The paper's metrics on hand-computed cases, and their input checks."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from estimation.geometry.metrics import (
    add_m,
    contact_error_m,
    force_error_n,
    surface_points,
    symmetry_group,
)
from estimation.geometry.se3 import invert_pose, make_pose, pose_from_rotvec


@pytest.fixture
def box():
    return trimesh.creation.box(extents=[0.03, 0.02, 0.075])


def test_surface_points_are_deterministic_and_on_the_surface(box):
    points = surface_points(box, 500, seed=3)
    assert points.shape == (500, 3)
    assert np.array_equal(points, surface_points(box, 500, seed=3))
    assert not np.array_equal(points, surface_points(box, 500, seed=4))
    _, distance_m, _ = trimesh.proximity.closest_point(box, points)
    assert np.max(distance_m) < 1e-12


@pytest.mark.parametrize("count", [0, -1, 2.5, True])
def test_surface_points_rejects_bad_counts(box, count):
    with pytest.raises(ValueError, match="count"):
        surface_points(box, count)


def test_add_of_identical_poses_is_zero(box):
    points = surface_points(box, 200)
    pose = pose_from_rotvec([0.3, -0.2, 1.0], [0.1, 0.2, 0.3])
    assert add_m(points, pose, pose) == 0.0
    assert add_m(points, np.eye(4), np.eye(4)) == 0.0


def test_add_of_a_pure_translation_is_its_length(box):
    points = surface_points(box, 200)
    world_T_truth = pose_from_rotvec([0.3, -0.2, 1.0], [0.1, 0.2, 0.3])
    world_T_estimate = make_pose(translation_m=[0.0006, 0.0008, 0.0]) @ world_T_truth
    assert add_m(points, world_T_estimate, world_T_truth) == pytest.approx(0.001, abs=1e-15)


def test_add_of_a_rotation_about_the_centroid_is_the_chord():
    # Four points at radius 10 mm about a centroid c; a rotation by angle about the z axis
    # through c moves each along a chord of length 2 r sin(angle / 2).
    radius_m, angle_rad = 0.01, 0.3
    centroid_m = np.array([0.02, -0.01, 0.05])
    points = centroid_m + radius_m * np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]])
    to_centroid = make_pose(translation_m=centroid_m)
    rotation = to_centroid @ pose_from_rotvec([0.0, 0.0, angle_rad]) @ invert_pose(to_centroid)
    world_T_truth = pose_from_rotvec([0.1, 0.2, -0.3], [0.5, 0.0, 0.1])
    chord_m = 2 * radius_m * np.sin(angle_rad / 2)
    assert add_m(points, world_T_truth @ rotation, world_T_truth) == pytest.approx(
        chord_m, rel=1e-12
    )
    # A point on the axis does not move: adding the centroid lowers the mean by a fifth.
    with_centre = np.vstack([points, centroid_m])
    assert add_m(with_centre, rotation, np.eye(4)) == pytest.approx(0.8 * chord_m, rel=1e-12)


@pytest.mark.parametrize(
    "points",
    [np.zeros((0, 3)), np.zeros((5, 2)), np.zeros(3), np.array([[0.0, np.nan, 0.0]])],
)
def test_add_rejects_bad_points(points):
    with pytest.raises(ValueError, match="object_points"):
        add_m(points, np.eye(4), np.eye(4))


def test_add_rejects_non_rigid_poses():
    points = np.zeros((3, 3))
    scaled = np.diag([2.0, 1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="world_T_estimate"):
        add_m(points, scaled, np.eye(4))
    with pytest.raises(ValueError, match="world_T_truth"):
        add_m(points, np.eye(4), np.eye(3))


def test_contact_error_is_the_distance_or_none():
    assert contact_error_m([0.0, 0.0, 0.0], [0.003, 0.004, 0.0]) == pytest.approx(0.005)
    assert contact_error_m(None, [0.0, 0.0, 0.0]) is None
    assert contact_error_m([0.0, 0.0, 0.0], None) is None
    assert contact_error_m(None, None) is None
    with pytest.raises(ValueError, match="estimate_point"):
        contact_error_m([0.0, 0.0], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="truth_point"):
        contact_error_m([0.0, 0.0, 0.0], [np.inf, 0.0, 0.0])


def test_force_error_is_the_norm_of_the_difference_or_none():
    assert force_error_n([1.0, 2.0, 2.0], [0.0, 0.0, 0.0]) == pytest.approx(3.0)
    assert force_error_n([1.0, -2.0, 5.0], [1.0, -2.0, 5.0]) == 0.0
    assert force_error_n(None, [1.0, 0.0, 0.0]) is None
    assert force_error_n([1.0, 0.0, 0.0], None) is None
    with pytest.raises(ValueError, match="estimate_force"):
        force_error_n([np.nan, 0.0, 0.0], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="truth_force"):
        force_error_n([0.0, 0.0, 0.0], np.zeros((1, 3)))


@pytest.mark.parametrize(
    "mesh, order",
    [
        (trimesh.creation.box(extents=[0.03, 0.02, 0.075]), 4),  # D2: three half-turns
        (trimesh.creation.cylinder(radius=0.01, height=0.05, sections=6), 12),  # D6
        (  # a slanted tip: no proper rotation but the identity (a mirror is not one)
            trimesh.creation.box(extents=[0.03, 0.02, 0.075]).slice_plane(
                [0, 0, 0.03], [-1, 0, -1], cap=True
            ),
            1,
        ),
    ],
)
def test_symmetry_group_is_every_rotation_that_maps_the_mesh_onto_itself(mesh, order):
    """Proper rotations only (a box has 4, not the 8 with reflections), each mapping the
    surface onto itself, and closed under composition."""
    assert mesh.is_watertight
    group = symmetry_group(mesh)
    assert len(group) == order
    assert np.array_equal(group[0], np.eye(4))
    for transform in group:
        assert np.linalg.det(transform[:3, :3]) == pytest.approx(1.0)
        moved = trimesh.transform_points(mesh.vertices, transform)
        _, distance_m, _ = trimesh.proximity.closest_point(mesh, moved)
        assert np.max(distance_m) < 1e-6
    rotations = np.stack([t[:3, :3] for t in group])
    for a in rotations:
        for b in rotations[:4]:
            assert np.min(np.abs(rotations - a @ b).max(axis=(1, 2))) < 1e-6


def test_add_over_symmetries_is_the_smallest_of_every_symmetry_s():
    """The bound that skips symmetries never skips the best one: the same minimum, to the
    bit, as placing the points under every symmetry (a 64-gon's 128 rotations, poses from
    near the truth to far off it)."""
    mesh = trimesh.creation.cylinder(radius=0.012, height=0.05, sections=64)
    group = symmetry_group(mesh)
    points = surface_points(mesh, 500)
    rng = np.random.default_rng(3)
    for trial in range(60):
        truth = make_pose(pose_from_rotvec(rng.normal(0.0, 1.0, 3))[:3, :3], rng.normal(0, 0.1, 3))
        offset = pose_from_rotvec(rng.normal(0.0, 0.3 * (trial % 4), 3), rng.normal(0, 0.003, 3))
        estimate = truth @ offset
        every = [add_m(points, estimate @ symmetry, truth) for symmetry in group]
        assert add_m(points, estimate, truth, group) == min(every)
