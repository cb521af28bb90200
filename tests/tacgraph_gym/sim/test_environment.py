"""The plate-and-step environment and custom environments."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from shapely.geometry import box

from tacgraph_gym.sim.environment import EnvironmentConfig, build_environment, load_environment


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
