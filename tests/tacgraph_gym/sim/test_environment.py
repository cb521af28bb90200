"""The plate-and-step environment, custom environments, and the insertion fixture."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
import trimesh
from shapely import affinity
from shapely.geometry import box

from estimation.geometry.se3 import make_pose, transform_points
from tacgraph_gym.sim.environment import (
    MAX_FIXTURE_PARTS,
    EnvironmentConfig,
    build_environment,
    build_fixture,
    load_environment,
)
from tacgraph_gym.sim.objects import INSERTION_OBJECTS, OBJECT_NAMES, load_object


def _first_hit(mesh: trimesh.Trimesh, origin_m, direction) -> np.ndarray:
    """The nearest ray hit, world frame, m."""
    origins = np.asarray([origin_m], float)
    hits, _, _ = mesh.ray.intersects_location(origins, np.asarray([direction], float))
    assert len(hits) > 0, "the ray missed the mesh"
    return hits[np.argmin(np.linalg.norm(hits - origins, axis=1))]


def _union_of_parts(parts) -> trimesh.Trimesh:
    return trimesh.boolean.union(
        [trimesh.convex.convex_hull(part) for part in parts], engine="manifold"
    )


def _surface_points(obj, count: int) -> np.ndarray:
    """(N, 3) vertices and seeded surface samples of the object, object frame, m."""
    samples, _ = trimesh.sample.sample_surface(obj.mesh, count, seed=0)
    return np.vstack([obj.mesh.vertices, samples])


def test_environment_is_a_plate_with_a_step():
    env = build_environment()
    assert env.source == "builtin"
    assert env.mesh.is_watertight and env.mesh.is_volume
    assert env.mesh.volume == pytest.approx(0.30 * 0.24 * 0.01 + 0.06 * 0.12 * 0.015, rel=1e-4)
    # The plate's top is z = 0 in front of the wall, the step's top is 15 mm up behind it.
    assert _first_hit(env.mesh, [-0.02, 0.03, 0.1], [0, 0, -1])[2] == pytest.approx(0, abs=1e-6)
    step_top = _first_hit(env.mesh, [0.03, 0.03, 0.1], [0, 0, -1])[2]
    assert step_top == pytest.approx(0.015, abs=1e-6)
    # The wall is the plane x = 0, facing -x.
    wall = _first_hit(env.mesh, [-0.1, 0.02, 0.0075], [1, 0, 0])
    assert wall[0] == pytest.approx(0.0, abs=1e-6)
    assert env.mesh.bounds[0, 2] == pytest.approx(-0.01, abs=1e-6)


def test_environment_convex_parts_make_up_the_mesh():
    env = build_environment()
    assert len(env.convex_parts) == 2
    assert _union_of_parts(env.convex_parts).volume == pytest.approx(env.mesh.volume, rel=1e-4)


def test_poke_region_spans_plate_wall_and_step_but_not_the_fixture():
    config = EnvironmentConfig()
    (x_min_m, x_max_m), (y_min_m, y_max_m) = build_environment(config).poke_region_m
    assert x_min_m < 0.0 < x_max_m <= config.step_size_m[0]  # both sides of the wall x = 0
    assert -config.step_size_m[1] / 2 <= y_min_m < 0.0 < y_max_m <= config.step_size_m[1] / 2
    assert not box(x_min_m, y_min_m, x_max_m, y_max_m).intersects(config.fixture_footprint())


def test_bad_configs_are_refused():
    with pytest.raises(ValueError, match="clearance_m"):
        EnvironmentConfig(clearance_m=-0.001)
    with pytest.raises(ValueError, match="hole_depth_m"):
        EnvironmentConfig(hole_depth_m=0.0)
    with pytest.raises(ValueError, match="fixture.*must lie on the plate"):
        EnvironmentConfig(fixture_center_m=(-0.14, 0.0))
    with pytest.raises(ValueError, match="overlaps the step"):
        EnvironmentConfig(fixture_center_m=(0.0, 0.0))


def test_custom_environment_loads(tmp_path):
    path = tmp_path / "table.stl"
    trimesh.creation.box(bounds=[[-0.2, -0.2, -0.02], [0.2, 0.2, 0.0]]).export(path)
    env = load_environment(path)
    assert env.convex_parts == ()  # a static concave trimesh in PyBullet
    assert env.mesh.is_watertight
    np.testing.assert_allclose(env.poke_region_m, [[-0.16, 0.16], [-0.16, 0.16]], atol=1e-6)
    assert env.source == str(path.resolve())


def test_custom_environment_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.obj"):
        load_environment(tmp_path / "missing.obj")
    text = tmp_path / "readme.txt"
    text.write_text("no mesh here\n")
    with pytest.raises(ValueError, match="readme.txt"):
        load_environment(text)
    open_box = trimesh.creation.box(extents=(0.3, 0.3, 0.01))
    open_box.update_faces(np.arange(len(open_box.faces)) > 1)
    open_box.export(tmp_path / "open.stl")
    with pytest.raises(ValueError, match="not watertight"):
        load_environment(tmp_path / "open.stl")
    trimesh.creation.box(extents=(300.0, 240.0, 10.0)).export(tmp_path / "plate_mm.stl")
    with pytest.raises(ValueError, match="millimetres"):
        load_environment(tmp_path / "plate_mm.stl")
    trimesh.creation.box(extents=(0.1, 0.1, 0.01)).export(tmp_path / "small.stl")
    with pytest.raises(ValueError, match="fixture footprint.*outside"):
        load_environment(tmp_path / "small.stl")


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
    fixture = build_fixture(load_object("cylinder"))
    np.testing.assert_allclose(
        fixture.world_T_hole, make_pose(translation_m=[-0.09, 0.0, 0.005]), atol=1e-12
    )


@pytest.mark.parametrize("name", INSERTION_OBJECTS)
def test_inserted_object_is_clear_of_the_fixture_but_not_when_shifted(name):
    obj = load_object(name)
    fixture = build_fixture(obj)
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
    fixture = build_fixture(obj)
    world_p = transform_points(fixture.world_T_hole, obj.mesh.vertices)
    assert world_p[:, 2].min() == pytest.approx(fixture.floor_z_m, abs=1e-6)
    section_world = affinity.translate(obj.cross_section, -0.09, 0.0)
    assert fixture.hole_world.centroid.distance(section_world.centroid) < 1e-6


def test_a_detailed_custom_outline_is_simplified_to_fit(tmp_path):
    path = tmp_path / "fine_peg.stl"
    trimesh.creation.cylinder(radius=0.01, height=0.07, sections=512).export(path)
    obj = load_object(path)
    assert len(obj.cross_section.exterior.coords) > MAX_FIXTURE_PARTS
    fixture = build_fixture(obj)
    assert len(fixture.convex_parts) < MAX_FIXTURE_PARTS
    assert fixture.mesh.is_watertight
    section_world = affinity.translate(obj.cross_section, -0.09, 0.0)
    clearance_m = EnvironmentConfig().clearance_m
    assert fixture.hole_world.contains(section_world.buffer(clearance_m / 2 - 2.5e-4))
