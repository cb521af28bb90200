"""h2's object samples and the contact guess."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
import trimesh

from estimation.factors.gtsam_factors import non_penetration_factor
from estimation.geometry.metrics import surface_points
from estimation.geometry.sdf import ExactSignedDistance
from estimation.tacgraph.graph import REST
from estimation.tacgraph.samples import contact_guess, penetration_samples


@pytest.fixture(scope="module")
def plate_sdf():
    plate = trimesh.creation.box((0.2, 0.2, 0.02))
    plate.apply_translation((0.0, 0.0, -0.01))  # top face at z = 0
    return ExactSignedDistance(plate)


def test_penetration_samples_are_the_area_samples_then_every_vertex():
    mesh = trimesh.creation.cylinder(radius=0.0125, height=0.075, sections=64)
    samples, area_count = penetration_samples(mesh, 400, 500)
    assert area_count == 400
    np.testing.assert_array_equal(samples[:400], surface_points(mesh, 400))
    np.testing.assert_array_equal(samples[400:], mesh.vertices)
    # The deepest point of a polyhedral surface in any direction is a vertex: the samples
    # reach exactly as far as the mesh does, whatever the direction.
    directions = np.random.default_rng(0).normal(size=(200, 3))
    np.testing.assert_allclose(
        (samples @ directions.T).max(axis=0), (mesh.vertices @ directions.T).max(axis=0)
    )
    assert not np.allclose(
        (samples[:400] @ directions.T).max(axis=0), (mesh.vertices @ directions.T).max(axis=0)
    )


def test_penetration_samples_take_a_seeded_subset_of_a_fine_mesh_s_vertices():
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.02)  # 2562 vertices
    samples, area_count = penetration_samples(mesh, 100, 300)
    vertices = samples[area_count:]
    assert vertices.shape == (300, 3)
    assert len(np.unique(vertices, axis=0)) == 300
    assert np.isin(vertices.view("V24"), np.asarray(mesh.vertices).view("V24")).all()
    again, _ = penetration_samples(mesh, 100, 300)
    np.testing.assert_array_equal(samples, again)
    alone, count = penetration_samples(mesh, 100, 0)
    assert count == 100 and alone.shape == (100, 3)
    with pytest.raises(ValueError, match="max_vertices"):
        penetration_samples(mesh, 100, -1)


def test_h2_sees_a_rim_that_sinks_between_the_area_samples(plate_sdf):
    """The cylinder's first-contact failure: tilted, its rim dips into the plate where no
    area sample lies. With the vertices, h2 pays for it; with area samples alone it cannot."""
    mesh = trimesh.creation.cylinder(radius=0.0125, height=0.075, sections=64)
    samples, area_count = penetration_samples(mesh, 400, 500)
    # Tilted 30 degrees, the turn about the axis whose lowest area sample stands highest
    # above the lowest vertex (median 0.36 mm, at most 2.2); then that vertex sinks 0.5 mm.
    best = None
    for phase in np.linspace(0.0, 2 * np.pi, 256, endpoint=False):
        rotation = trimesh.transformations.euler_matrix(np.radians(30), 0.0, phase, "rxyz")
        z = samples @ rotation[:3, :3].T[:, 2]
        gap = z[:area_count].min() - z[area_count:].min()
        if best is None or gap > best[0]:
            best = (gap, rotation, z[area_count:].min())
    gap_m, world_T_object, lowest_m = best
    assert gap_m > 1e-3  # the area samples miss the rim's lowest point by over 1 mm
    world_T_object = world_T_object.copy()
    world_T_object[2, 3] = -lowest_m - 5e-4
    values = gtsam.Values()
    values.insert(REST, gtsam.Pose3(world_T_object))
    eye = np.eye(4)

    def h2_cost(points):
        world_z = points @ world_T_object[:3, :3].T[:, 2] + world_T_object[2, 3]
        near = world_z < 0.01
        factor = non_penetration_factor(REST, eye, eye, points[near], plate_sdf, 5e-4)
        return factor.error(values)

    assert h2_cost(samples[:area_count]) == 0.0
    # The plate's distance is the height: each sunk vertex pays (depth / sigma)² / 2, the
    # deepest one 0.5 of it.
    world_z = samples[area_count:] @ world_T_object[:3, :3].T[:, 2] + world_T_object[2, 3]
    depth_m = np.maximum(-world_z, 0.0)
    assert depth_m.max() == pytest.approx(5e-4)
    expected = 0.5 * np.sum((depth_m / 5e-4) ** 2)
    assert h2_cost(samples) == pytest.approx(expected, rel=1e-6)


def test_the_contact_guess_keeps_to_the_area_samples(plate_sdf):
    """The vertices are in h2 only: a vertex deeper than every area sample is not the guess,
    which is the deepest area sample moved along the gradient onto the surface."""
    count, area = 30, 20
    world_p = np.random.default_rng(1).normal(size=(count, 3))
    value = np.linspace(0.001, 0.002, count)
    gradient = np.tile([0.0, 0.0, 1.0], (count, 1))
    value[area + 3] = -0.005  # a vertex, deepest of all
    value[7] = -0.001  # the deepest area sample
    contact = contact_guess(world_p, value, gradient, area, plate_sdf)
    np.testing.assert_allclose(contact, world_p[7] + [0.0, 0.0, 0.001])


def test_with_no_sample_on_the_grid_the_contact_guess_asks_the_exact_distance(plate_sdf):
    """Every broad-phase value +inf: the guess is the area sample closest to the plate,
    projected onto its top face (z = 0)."""
    world_p = np.array([[0.0, 0.0, 0.05], [0.01, 0.02, 0.03], [0.0, 0.0, 0.001]])
    value, gradient = np.full(3, np.inf), np.zeros((3, 3))
    contact = contact_guess(world_p, value, gradient, 2, plate_sdf)  # the third is a vertex
    np.testing.assert_allclose(contact, [0.01, 0.02, 0.0], atol=1e-12)
