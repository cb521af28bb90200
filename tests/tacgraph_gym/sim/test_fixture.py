"""The insertion fixture: a watertight block whose blind hole fits the object with clearance."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
import trimesh
from shapely import affinity

from estimation.geometry.se3 import make_pose, transform_points
from tacgraph_gym.sim.environment import EnvironmentConfig
from tacgraph_gym.sim.fixture import MAX_FIXTURE_PARTS, build_fixture
from tacgraph_gym.sim.objects import INSERTION_OBJECTS, OBJECT_NAMES, load_object

CONFIG = EnvironmentConfig()


def _union_of_parts(parts) -> trimesh.Trimesh:
    return trimesh.boolean.union(
        [trimesh.convex.convex_hull(part) for part in parts], engine="manifold"
    )


def _surface_points(obj, count: int) -> np.ndarray:
    """(N, 3) vertices and seeded surface samples of the object, object frame, m."""
    samples, _ = trimesh.sample.sample_surface(obj.mesh, count, seed=0)
    return np.vstack([obj.mesh.vertices, samples])


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_fixture_is_a_watertight_block_with_a_blind_hole(name):
    config = EnvironmentConfig()
    obj = load_object(name)
    fixture = build_fixture(obj, config)
    assert fixture.mesh.is_watertight and fixture.mesh.is_volume
    assert fixture.floor_z_m == pytest.approx(0.005)
    assert fixture.top_z_m == pytest.approx(0.030)
    np.testing.assert_allclose(
        fixture.mesh.bounds, [[-0.125, -0.035, 0.0], [-0.055, 0.035, 0.03]], atol=1e-6
    )
    block_m3 = 0.07 * 0.07 * 0.03
    assert fixture.mesh.volume == pytest.approx(
        block_m3 - fixture.hole_world.area * 0.025, rel=1e-4
    )
    assert len(fixture.convex_parts) < MAX_FIXTURE_PARTS
    union = _union_of_parts(fixture.convex_parts)
    assert union.volume == pytest.approx(fixture.mesh.volume, rel=1e-3)


@pytest.mark.parametrize("name", INSERTION_OBJECTS)
def test_hole_has_the_clearance(name):
    config = EnvironmentConfig()
    obj = load_object(name)
    fixture = build_fixture(obj, config)
    section_world = affinity.translate(obj.cross_section, *config.fixture_center_m)
    shrunk = fixture.hole_world.buffer(-config.clearance_m / 2)
    assert shrunk.symmetric_difference(section_world).area < 0.01 * section_world.area
    assert fixture.hole_world.contains(section_world)
    # Everywhere the gap to the hole's edge is half the clearance.
    gap_m = section_world.exterior.hausdorff_distance(fixture.hole_world.exterior)
    assert gap_m == pytest.approx(config.clearance_m / 2, abs=1e-4)


def test_world_T_hole_is_the_hole_floor_translation():
    fixture = build_fixture(load_object("cylinder"), CONFIG)
    np.testing.assert_allclose(
        fixture.world_T_hole, make_pose(translation_m=[-0.09, 0.0, 0.005]), atol=1e-12
    )


@pytest.mark.parametrize("name", INSERTION_OBJECTS)
def test_inserted_object_is_clear_of_the_fixture_but_not_when_shifted(name):
    obj = load_object(name)
    fixture = build_fixture(obj, CONFIG)
    object_p = _surface_points(obj, 3000)
    # Lift 0.1 mm off the floor so no point lies exactly on the fixture's surface.
    world_T_object = fixture.world_T_hole @ make_pose(translation_m=[0.0, 0.0, 1e-4])
    world_p = transform_points(world_T_object, object_p)
    assert world_p[:, 2].min() == pytest.approx(fixture.floor_z_m + 1e-4, abs=1e-6)
    assert not fixture.mesh.contains(world_p).any()
    below_top = world_p[world_p[:, 2] < fixture.top_z_m]
    assert shapely.contains_xy(fixture.hole_world, below_top[:, 0], below_top[:, 1]).all()

    for shift_m in ([0.003, 0.0, 0.0], [0.0, -0.003, 0.0]):
        shifted_p = transform_points(make_pose(translation_m=shift_m) @ world_T_object, object_p)
        assert fixture.mesh.contains(shifted_p).any()


def test_an_object_too_big_for_the_fixture_says_what_size_fits():
    small = EnvironmentConfig(fixture_size_m=(0.035, 0.035))
    # A 25 mm peg in a 28 mm hole needs 28 + 2 x 5 = 38 mm of fixture.
    with pytest.raises(ValueError, match=r"does not fit.*at least \(0\.038, 0\.038\) m"):
        build_fixture(load_object("cylinder"), small)
    assert build_fixture(load_object("wrench"), small).mesh.is_watertight  # 17 x 9 mm hole


def test_a_custom_object_off_its_origin_is_still_centred(tmp_path):
    peg = trimesh.creation.box(bounds=[[0.0, 0.0, 0.02], [0.02, 0.01, 0.09]])
    path = tmp_path / "offset_peg.stl"
    peg.export(path)
    obj = load_object(path)
    fixture = build_fixture(obj, CONFIG)
    world_p = transform_points(fixture.world_T_hole, obj.mesh.vertices)
    assert world_p[:, 2].min() == pytest.approx(fixture.floor_z_m, abs=1e-6)
    section_world = affinity.translate(obj.cross_section, -0.09, 0.0)
    assert fixture.hole_world.centroid.distance(section_world.centroid) < 1e-6


def test_a_detailed_custom_outline_is_simplified_to_fit(tmp_path):
    path = tmp_path / "fine_peg.stl"
    trimesh.creation.cylinder(radius=0.01, height=0.07, sections=512).export(path)
    obj = load_object(path)
    assert len(obj.cross_section.exterior.coords) > MAX_FIXTURE_PARTS
    fixture = build_fixture(obj, CONFIG)
    assert len(fixture.convex_parts) < MAX_FIXTURE_PARTS
    assert fixture.mesh.is_watertight
    section_world = affinity.translate(obj.cross_section, -0.09, 0.0)
    clearance_m = EnvironmentConfig().clearance_m
    assert fixture.hole_world.contains(section_world.buffer(clearance_m / 2 - 2.5e-4))
