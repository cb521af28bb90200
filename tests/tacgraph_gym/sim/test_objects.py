"""The built-in objects' geometry, custom mesh loading, and every bad-input error."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from tacgraph_gym.sim import objects
from tacgraph_gym.sim.objects import (
    INSERTION_OBJECTS,
    OBJECT_NAMES,
    TEST_OBJECTS,
    TRAIN_OBJECTS,
    load_object,
    min_grasp_width_m,
)


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    """Keeps V-HACD results of these tests out of the user's cache."""
    cache_dir = tmp_path / "cache"
    monkeypatch.setenv("TACGRAPH_CACHE", str(cache_dir))
    yield cache_dir


def _union_of_parts(parts) -> trimesh.Trimesh:
    hulls = [trimesh.convex.convex_hull(part) for part in parts]
    return hulls[0] if len(hulls) == 1 else trimesh.boolean.union(hulls, engine="manifold")


def _l_shape() -> trimesh.Trimesh:
    """A concave 20 mm square post with a 30 mm arm at its top, tip at z = 0."""
    post = trimesh.creation.box(bounds=[[-0.01, -0.01, 0.0], [0.01, 0.01, 0.07]])
    arm = trimesh.creation.box(bounds=[[-0.01, -0.01, 0.05], [0.04, 0.01, 0.07]])
    return trimesh.boolean.union([post, arm], engine="manifold")


def test_object_lists_are_consistent():
    assert set(TRAIN_OBJECTS) | set(TEST_OBJECTS) == set(OBJECT_NAMES)
    assert not set(TRAIN_OBJECTS) & set(TEST_OBJECTS)
    assert set(INSERTION_OBJECTS) <= set(OBJECT_NAMES)


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_builtin_is_a_watertight_graspable_solid(name):
    obj = load_object(name)
    assert obj.name == name and obj.source == "builtin"
    assert obj.mesh.is_watertight and obj.mesh.is_volume
    assert obj.mesh.volume > 1e-6  # > 1 cm^3
    assert min_grasp_width_m(obj.mesh) <= 0.07
    assert obj.mesh.extents[2] >= 0.060  # the grasp sits well above the 25 mm insertion
    assert obj.mesh.extents.max() < 0.2


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_builtin_convex_parts_are_convex_and_make_up_the_mesh(name):
    obj = load_object(name)
    for part in obj.convex_parts:
        assert part.ndim == 2 and part.shape[1] == 3 and not part.flags.writeable
        # PyBullet uses each part's hull: a hull poking out of the mesh means a concave part.
        hull = trimesh.convex.convex_hull(part)
        assert obj.mesh.nearest.signed_distance(hull.vertices).min() > -1e-6
    # The hulls lie inside the mesh and fill its volume, so their union is the mesh.
    union = _union_of_parts(obj.convex_parts)
    assert union.volume == pytest.approx(obj.mesh.volume, rel=0.02)
    assert union.nearest.signed_distance(obj.mesh.vertices).min() > -1e-4


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_builtin_tip_at_origin_and_cross_section_centred(name):
    obj = load_object(name)
    assert obj.tip_z_m == pytest.approx(0.0, abs=1e-9)
    centroid = obj.cross_section.centroid
    assert (centroid.x, centroid.y) == pytest.approx((0.0, 0.0), abs=1e-6)
    assert obj.cross_section.is_valid and obj.cross_section.area > 0


@pytest.mark.parametrize(
    ("name", "area_m2", "rel"),
    [
        ("cylinder", np.pi * 0.0125**2, 0.005),
        ("rectangle", 0.030 * 0.020, 1e-6),
        ("quarter_cylinder", np.pi * 0.032**2 / 4, 0.005),
        ("slanted_rectangle", 0.030 * 0.020, 1e-6),  # the slant ends 15 mm up, inside 25 mm
        ("wrench", 0.014 * 0.006, 1e-6),
        ("screwdriver", np.pi * 0.0035**2, 0.03),  # shaft plus the blade's corners
    ],
)
def test_cross_section_area(name, area_m2, rel):
    assert load_object(name).cross_section.area == pytest.approx(area_m2, rel=rel)


def test_cross_section_follows_the_insertion_depth():
    # Only the wrench's 14 x 6 mm handle is within 25 mm of the tip; 110 mm takes in the
    # head, whose silhouette from below is 34 x 6 mm.
    deep = load_object("wrench", insertion_depth_m=0.11).cross_section
    assert deep.area == pytest.approx(0.034 * 0.006, rel=1e-3)
    shallow = load_object("slanted_rectangle", insertion_depth_m=0.005).cross_section
    assert shallow.area == pytest.approx(0.030 * 0.020 * 5 / 15, rel=1e-3)
    assert shallow.bounds[0] == pytest.approx(-0.015, abs=1e-6)  # the low end is at -x


def test_builtins_load_fast_and_are_shared():
    assert load_object("wrench") is load_object("wrench")
    assert load_object("wrench").mesh_hash == load_object("wrench").mesh_hash
    assert load_object("wrench").mesh_hash != load_object("cylinder").mesh_hash


def test_min_grasp_width_of_a_box():
    mesh = trimesh.creation.box(extents=(0.03, 0.02, 0.5))  # its long z never counts
    mesh.apply_transform(trimesh.transformations.rotation_matrix(0.3, [0.0, 0.0, 1.0]))
    assert min_grasp_width_m(mesh) == pytest.approx(0.02, rel=1e-3)


@pytest.mark.parametrize("suffix", [".stl", ".obj", ".ply"])
def test_custom_convex_mesh_loads_from_every_format(tmp_path, suffix):
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.010)
    path = tmp_path / f"ball{suffix}"
    sphere.export(path)
    obj = load_object(path)
    assert obj.name == "ball" and obj.source == str(path.resolve())
    assert obj.mesh.volume == pytest.approx(sphere.volume, rel=1e-4)
    assert len(obj.convex_parts) == 1
    assert obj.tip_z_m == pytest.approx(-0.010, abs=1e-6)
    assert obj.cross_section.area == pytest.approx(np.pi * 0.010**2, rel=0.05)
    assert load_object(str(path)).mesh_hash == obj.mesh_hash


def test_custom_concave_mesh_is_decomposed_and_cached(tmp_path, monkeypatch, _private_cache):
    path = tmp_path / "ell.stl"
    mesh = _l_shape()
    mesh.export(path)
    obj = load_object(path)
    assert len(obj.convex_parts) >= 2
    union = _union_of_parts(obj.convex_parts)
    covered = trimesh.boolean.intersection([union, obj.mesh], engine="manifold")
    assert covered.volume > 0.9 * mesh.volume
    assert union.volume < 1.2 * mesh.volume  # V-HACD hulls may bulge a little
    assert obj.cross_section.area == pytest.approx(0.020 * 0.020, rel=1e-3)  # the post only

    cache_files = sorted((_private_cache / "vhacd").iterdir())
    assert [f.name for f in cache_files] == [f"{obj.mesh_hash}.npz"]

    def no_vhacd(_mesh):
        raise AssertionError("the cached decomposition should have been used")

    monkeypatch.setattr(objects, "_vhacd_parts", no_vhacd)
    again = load_object(path)
    assert len(again.convex_parts) == len(obj.convex_parts)
    for cached, fresh in zip(again.convex_parts, obj.convex_parts, strict=True):
        np.testing.assert_array_equal(cached, fresh)


def test_corrupt_cache_is_recomputed(tmp_path, _private_cache):
    path = tmp_path / "ell.obj"
    _l_shape().export(path)
    obj = load_object(path)
    cache_file = _private_cache / "vhacd" / f"{obj.mesh_hash}.npz"
    good_bytes = cache_file.read_bytes()
    for corrupt in (good_bytes[: len(good_bytes) // 2], b"not a zip"):
        cache_file.write_bytes(corrupt)
        assert len(load_object(path).convex_parts) == len(obj.convex_parts)
        with np.load(cache_file) as rewritten:  # the cache was repaired
            assert len(rewritten.files) == len(obj.convex_parts)
    assert not list(cache_file.parent.glob("*.tmp"))


def test_unknown_name_lists_the_choices():
    with pytest.raises(ValueError, match="cylnder.*cylinder.*screwdriver.*STL/OBJ/PLY"):
        load_object("cylnder")


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.stl"):
        load_object(tmp_path / "nowhere.stl")
    with pytest.raises(FileNotFoundError, match="peg.obj"):
        load_object("peg.obj")


@pytest.mark.parametrize("suffix", [".txt", ".stl", ".obj"])
def test_text_file_is_not_a_mesh(tmp_path, suffix):
    path = tmp_path / f"notes{suffix}"
    path.write_text("these are my notes\nnot a mesh at all\n")
    with pytest.raises(ValueError, match=f"notes{suffix}"):
        load_object(path)


def test_point_cloud_is_not_a_mesh(tmp_path):
    path = tmp_path / "scan.ply"
    points = np.random.default_rng(0).uniform(-0.01, 0.01, (50, 3))
    trimesh.PointCloud(points).export(path)
    with pytest.raises(ValueError, match="scan.ply.*(point cloud|not a triangle mesh)"):
        load_object(path)


def test_empty_file(tmp_path):
    path = tmp_path / "empty.stl"
    path.write_bytes(b"")
    with pytest.raises(ValueError, match="empty.stl.*no faces"):
        load_object(path)


def test_open_mesh_is_refused_with_a_hint(tmp_path):
    mesh = trimesh.creation.box(extents=(0.02, 0.02, 0.06))
    mesh.update_faces(np.arange(len(mesh.faces)) > 0)  # knock one triangle out
    path = tmp_path / "open.stl"
    mesh.export(path)
    with pytest.raises(ValueError, match="open.stl is not watertight.*fill_holes"):
        load_object(path)


def test_millimetre_mesh_is_refused(tmp_path):
    path = tmp_path / "peg_mm.stl"
    trimesh.creation.box(extents=(25.0, 25.0, 75.0)).export(path)
    with pytest.raises(ValueError, match="millimetres.*metres.*0.001"):
        load_object(path)


def test_thin_mesh_is_degenerate(tmp_path):
    path = tmp_path / "sheet.stl"
    trimesh.creation.box(extents=(0.02, 0.02, 0.0004)).export(path)
    with pytest.raises(ValueError, match="sheet.stl is degenerate.*thinner than 1 mm"):
        load_object(path)


def test_tiny_volume_is_degenerate(tmp_path):
    # A 3 x 3 x 0.05 mm flake tilted 45 deg: every extent > 1 mm, but only 0.45 mm^3.
    flake = trimesh.creation.box(extents=(0.003, 0.003, 0.00005))
    flake.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 4, [1.0, 0.0, 0.0]))
    path = tmp_path / "flake.stl"
    flake.export(path)
    with pytest.raises(ValueError, match="flake.stl is degenerate.*volume"):
        load_object(path)


def test_too_wide_object_gives_both_widths(tmp_path):
    path = tmp_path / "slab.stl"
    trimesh.creation.box(extents=(0.09, 0.08, 0.06)).export(path)
    with pytest.raises(ValueError, match=r"too wide.*80\.0 mm.*70\.0 mm"):
        load_object(path)
    assert load_object(path, max_width_m=0.085).name == "slab"
    with pytest.raises(ValueError, match=r"too wide.*25\.0 mm.*20\.0 mm"):
        load_object("cylinder", max_width_m=0.02)


def test_bad_arguments():
    with pytest.raises(ValueError, match="insertion_depth_m"):
        load_object("cylinder", insertion_depth_m=0.0)
    with pytest.raises(ValueError, match="max_width_m"):
        load_object("cylinder", max_width_m=float("nan"))
