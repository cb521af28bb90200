"""Signed distances of a box and a sphere against their formulas, gradients against finite
differences, the off-grid fallback, the cache, and every bad-input error."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from estimation.geometry import sdf, sdf_kernels
from estimation.geometry.sdf import (
    ExactSignedDistance,
    SdfConfig,
    SignedDistanceField,
    clear_memory_cache,
    signed_distance_field,
)

# A box that is not centred on the grid's nodes, and its half extents, m.
BOX_CENTER_M = np.array([0.0013, -0.0021, 0.0007])
BOX_HALF_M = np.array([0.02, 0.015, 0.01])
SPHERE_RADIUS_M = 0.02
# Coarse grids keep the suite fast; the formulas below scale with the voxel.
TEST_CONFIG = SdfConfig(voxel_m=0.001, padding_m=0.005)
FD_STEP_M = 1e-6


def box_sdf_m(points_m: np.ndarray) -> np.ndarray:
    q = np.abs(points_m - BOX_CENTER_M) - BOX_HALF_M
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)


@pytest.fixture(scope="module")
def box_mesh():
    return trimesh.creation.box(
        extents=2 * BOX_HALF_M, transform=trimesh.transformations.translation_matrix(BOX_CENTER_M)
    )


@pytest.fixture(scope="module")
def sphere_mesh():
    return trimesh.creation.icosphere(subdivisions=4, radius=SPHERE_RADIUS_M)


@pytest.fixture(scope="module")
def box_grid(box_mesh):
    return SignedDistanceField(box_mesh, TEST_CONFIG)


@pytest.fixture(scope="module")
def sphere_grid(sphere_mesh):
    return SignedDistanceField(sphere_mesh, TEST_CONFIG)


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    """Keeps grids of these tests out of the user's cache and out of other tests' memory."""
    cache_dir = tmp_path / "cache"
    monkeypatch.setenv("TACGRAPH_CACHE", str(cache_dir))
    clear_memory_cache()
    yield cache_dir
    clear_memory_cache()


def _mesh_deviation_m(sphere_mesh) -> float:
    """How far the icosphere's faces sink below the true sphere, m."""
    plane_offsets_m = np.einsum(
        "ij,ij->i", sphere_mesh.face_normals, sphere_mesh.vertices[sphere_mesh.faces[:, 0]]
    )
    return SPHERE_RADIUS_M - float(plane_offsets_m.min())


def _near_sphere_points(rng, count, shell_m) -> np.ndarray:
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    radii_m = SPHERE_RADIUS_M + rng.uniform(-shell_m, shell_m, count)
    return directions * radii_m[:, None]


def _flat_region_points(rng, count_per_face) -> np.ndarray:
    """Points within 3 mm of a box face, at least 6 mm from its edges, all six faces.

    Every grid cell around them lies where the box's SDF is linear (one face is closest).
    """
    points = []
    for axis in range(3):
        for side in (-1.0, 1.0):
            p = rng.uniform(-1, 1, (count_per_face, 3)) * (BOX_HALF_M - 0.006)
            p[:, axis] = side * (BOX_HALF_M[axis] + rng.uniform(-0.003, 0.003, count_per_face))
            points.append(p + BOX_CENTER_M)
    return np.vstack(points)


def _interior_of_cells(field, points_m, margin=0.1) -> np.ndarray:
    """The points whose position within their grid cell is in [margin, 1 - margin] per axis."""
    fraction = np.mod((points_m - field.bounds_m[0]) / field.config.voxel_m, 1.0)
    return points_m[np.all((fraction > margin) & (fraction < 1 - margin), axis=1)]


def _central_differences(evaluate, points_m) -> np.ndarray:
    columns = []
    for axis in range(3):
        step = np.zeros(3)
        step[axis] = FD_STEP_M
        columns.append((evaluate(points_m + step) - evaluate(points_m - step)) / (2 * FD_STEP_M))
    return np.stack(columns, axis=1)


def test_exact_box_matches_the_formula_everywhere(box_mesh):
    rng = np.random.default_rng(0)
    points_m = BOX_CENTER_M + rng.uniform(-1.5, 1.5, (3000, 3)) * BOX_HALF_M
    value_m = ExactSignedDistance(box_mesh).value(points_m)
    assert np.any(value_m < 0) and np.any(value_m > 0)
    np.testing.assert_allclose(value_m, box_sdf_m(points_m), rtol=0, atol=1e-12)


def test_grid_box_matches_the_formula_on_flat_regions(box_grid):
    points_m = _flat_region_points(np.random.default_rng(1), 300)
    value_m = box_grid.value(points_m)
    truth_m = box_sdf_m(points_m)
    assert np.any(truth_m < 0) and np.any(truth_m > 0)
    np.testing.assert_allclose(value_m, truth_m, rtol=0, atol=1e-5)
    _, gradient = box_grid.value_and_gradient(points_m)
    np.testing.assert_allclose(np.linalg.norm(gradient, axis=1), 1.0, atol=1e-4)


def test_grid_box_is_within_a_voxel_of_the_formula_everywhere(box_grid):
    # Near edges and corners the trilinear interpolant rounds the SDF, by less than a voxel.
    rng = np.random.default_rng(2)
    points_m = BOX_CENTER_M + rng.uniform(-1.3, 1.3, (3000, 3)) * BOX_HALF_M
    error_m = np.abs(box_grid.value(points_m) - box_sdf_m(points_m))
    assert error_m.max() < 0.5 * box_grid.config.voxel_m


def test_sphere_matches_the_formula(sphere_mesh, sphere_grid):
    points_m = _near_sphere_points(np.random.default_rng(3), 3000, shell_m=0.005)
    truth_m = np.linalg.norm(points_m, axis=1) - SPHERE_RADIUS_M
    deviation_m = _mesh_deviation_m(sphere_mesh)
    exact_m = ExactSignedDistance(sphere_mesh).value(points_m)
    assert np.abs(exact_m - truth_m).max() <= deviation_m * (1 + 1e-9)
    # Trilinear interpolation of |x| - R errs by at most voxel^2 / (4 R).
    voxel_m = sphere_grid.config.voxel_m
    grid_m = sphere_grid.value(points_m)
    assert np.abs(grid_m - truth_m).max() <= deviation_m + voxel_m**2 / (4 * SPHERE_RADIUS_M)


@pytest.mark.parametrize("which", ["box", "sphere"])
def test_grid_gradient_matches_finite_differences(which, box_grid, sphere_grid):
    field = box_grid if which == "box" else sphere_grid
    rng = np.random.default_rng(4)
    lower_m, upper_m = field.bounds_m
    points_m = _interior_of_cells(field, rng.uniform(lower_m, upper_m, (3000, 3)))
    assert len(points_m) > 1000
    _, gradient = field.value_and_gradient(points_m)
    np.testing.assert_allclose(
        gradient, _central_differences(field.value, points_m), rtol=0, atol=1e-6
    )


def test_exact_gradient_matches_finite_differences(box_mesh, sphere_mesh):
    rng = np.random.default_rng(5)
    # Outside a convex mesh the distance is smooth; inside the box, near a face it is linear.
    cases = [
        (sphere_mesh, _near_sphere_points(rng, 500, 0.004), False),
        (box_mesh, BOX_CENTER_M + rng.uniform(-2, 2, (3000, 3)) * BOX_HALF_M, False),
        (box_mesh, _flat_region_points(rng, 50), True),
    ]
    for mesh, points_m, keep_inside in cases:
        exact = ExactSignedDistance(mesh)
        value_m = exact.value(points_m)
        points_m = points_m[(np.abs(value_m) > 1e-3) & ((value_m > 0) | keep_inside)]
        assert len(points_m) > 100
        value_m, gradient = exact.value_and_gradient(points_m)
        np.testing.assert_allclose(np.linalg.norm(gradient, axis=1), 1.0, atol=1e-12)
        # Outside a polyhedron the distance is C1, but its curvature (0 over a face, 1 / d
        # about an edge) jumps between regions: a difference straddling a boundary errs by
        # up to step / (4 d).
        error = np.abs(gradient - _central_differences(exact.value, points_m)).max(axis=1)
        assert np.all(error <= 1e-6 + FD_STEP_M / (4 * np.abs(value_m)))
        assert np.median(error) < 1e-8


def test_grid_gradient_is_about_unit_near_the_surface(sphere_grid):
    points_m = _near_sphere_points(np.random.default_rng(6), 2000, shell_m=0.001)
    value_m, gradient = sphere_grid.value_and_gradient(points_m)
    norms = np.linalg.norm(gradient, axis=1)
    # The interpolant's gradient errs by about voxel / R (5 % here) at worst.
    assert np.abs(norms - 1.0).max() < 2 * sphere_grid.config.voxel_m / SPHERE_RADIUS_M
    radial = points_m / np.linalg.norm(points_m, axis=1, keepdims=True)
    assert np.min(np.sum(gradient * radial, axis=1) / norms) > np.cos(np.radians(3.0))
    assert np.all(np.abs(value_m) < 0.0011)


def test_exact_gradient_on_the_surface_is_the_face_normal(box_mesh):
    normals = np.vstack([np.eye(3), -np.eye(3)])
    face_centers_m = BOX_CENTER_M + normals * BOX_HALF_M
    value_m, gradient = ExactSignedDistance(box_mesh).value_and_gradient(face_centers_m)
    np.testing.assert_allclose(value_m, 0.0, atol=1e-15)
    np.testing.assert_allclose(gradient, normals, atol=1e-12)


def test_off_grid_points_fall_back_to_the_exact_distance(box_mesh, box_grid):
    rng = np.random.default_rng(7)
    lower_m, upper_m = box_grid.bounds_m
    off_grid_m = np.vstack(
        [
            rng.uniform(upper_m + 1e-4, upper_m + 0.05, (50, 3)),
            rng.uniform(lower_m - 0.05, lower_m - 1e-4, (50, 3)),
            [[upper_m[0] + 1e-9, 0.0, 0.0], [0.0, lower_m[1] - 1e-9, 0.0]],
        ]
    )
    on_grid_m = rng.uniform(lower_m, upper_m, (100, 3))
    mixed_m = np.vstack([on_grid_m, off_grid_m])
    order = rng.permutation(len(mixed_m))
    value_m, gradient = box_grid.value_and_gradient(mixed_m[order])
    exact_value_m, exact_gradient = ExactSignedDistance(box_mesh).value_and_gradient(off_grid_m)
    grid_value_m, grid_gradient = box_grid.value_and_gradient(on_grid_m)
    off = order >= len(on_grid_m)
    np.testing.assert_array_equal(value_m[off], exact_value_m[order[off] - len(on_grid_m)])
    np.testing.assert_array_equal(gradient[off], exact_gradient[order[off] - len(on_grid_m)])
    np.testing.assert_array_equal(value_m[~off], grid_value_m[order[~off]])
    np.testing.assert_array_equal(gradient[~off], grid_gradient[order[~off]])
    np.testing.assert_allclose(exact_value_m, box_sdf_m(off_grid_m), atol=1e-12)
    np.testing.assert_array_equal(box_grid.value(off_grid_m), exact_value_m)


def test_the_bounded_evaluation_is_the_grid_on_it_and_a_tight_upper_bound_off_it(box_grid):
    """ICP's cheap off-grid distance: the grid's value on the grid; off it, at least the true
    distance and at most twice the distance beyond the grid's box more; its gradient the
    bound's own (finite differences)."""
    rng = np.random.default_rng(8)
    lower_m, upper_m = box_grid.bounds_m
    on_m = rng.uniform(lower_m, upper_m, (200, 3))
    off_m = np.vstack(
        [
            rng.uniform(upper_m + 1e-3, upper_m + 0.05, (50, 3)),  # beyond a corner
            rng.uniform(lower_m - 0.05, lower_m - 1e-3, (50, 3)),
            np.column_stack(  # beyond one face only
                [rng.uniform(upper_m[0] + 1e-3, upper_m[0] + 0.05, 50)]
                + [rng.uniform(lower_m[i] + 1e-3, upper_m[i] - 1e-3, 50) for i in (1, 2)]
            ),
        ]
    )
    value_m, gradient = box_grid.evaluate_bounded(on_m)
    grid_value_m, grid_gradient = box_grid.value_and_gradient(on_m)
    np.testing.assert_array_equal(value_m, grid_value_m)
    np.testing.assert_array_equal(gradient, grid_gradient)
    value_m, gradient = box_grid.evaluate_bounded(off_m)
    beyond_m = np.linalg.norm(off_m - np.clip(off_m, lower_m, upper_m), axis=1)
    excess_m = value_m - box_sdf_m(off_m)
    assert np.all(excess_m >= -1e-7) and np.all(excess_m <= 2 * beyond_m + 1e-7)
    assert np.any(excess_m > 1e-4)  # a bound, not the exact distance
    bound = lambda p: box_grid.evaluate_bounded(np.ascontiguousarray(p), False)[0]  # noqa: E731
    np.testing.assert_allclose(gradient, _central_differences(bound, off_m), atol=1e-5)
    np.testing.assert_array_equal(box_grid.evaluate_bounded(off_m, False)[0], value_m)


def test_value_is_the_same_with_and_without_the_gradient(box_mesh, sphere_grid):
    points_m = _near_sphere_points(np.random.default_rng(8), 500, 0.03)
    for evaluator in (sphere_grid, ExactSignedDistance(box_mesh)):
        np.testing.assert_array_equal(
            evaluator.value(points_m), evaluator.value_and_gradient(points_m)[0]
        )


def test_grid_covers_the_padded_mesh_bounds(box_mesh, box_grid):
    lower_m, upper_m = box_grid.bounds_m
    np.testing.assert_allclose(lower_m, box_mesh.bounds[0] - TEST_CONFIG.padding_m)
    assert np.all(upper_m >= box_mesh.bounds[1] + TEST_CONFIG.padding_m - 1e-12)
    assert np.all(upper_m < box_mesh.bounds[1] + TEST_CONFIG.padding_m + TEST_CONFIG.voxel_m)
    assert box_grid.values_m.dtype == np.float32 and not box_grid.values_m.flags.writeable
    assert box_grid.nbytes == 4 * box_grid.values_m.size


def test_grid_reproduces_its_nodes_up_to_the_last_one(box_mesh, sphere_grid):
    shape = np.array(sphere_grid.values_m.shape)
    rng = np.random.default_rng(10)
    nodes = np.vstack([np.zeros(3, int), shape - 1, rng.integers(0, shape, (200, 3))])
    nodes[2:10, 0] = shape[0] - 1
    points_m = sphere_grid.bounds_m[0] + sphere_grid.config.voxel_m * nodes
    want_m = sphere_grid.values_m[tuple(nodes.T)]
    np.testing.assert_allclose(sphere_grid.value(points_m), want_m, rtol=0, atol=1e-8)
    np.testing.assert_allclose(sphere_grid.value(sphere_grid.bounds_m), want_m[:2], atol=1e-8)


def test_explicit_bounds_are_used(box_mesh):
    bounds_m = np.array([[-0.03, -0.02, -0.001], [0.03, 0.02, 0.02]])
    field = SignedDistanceField(box_mesh, TEST_CONFIG, bounds_m)
    np.testing.assert_allclose(field.bounds_m[0], bounds_m[0])
    assert field.values_m.shape == (61, 41, 22)
    with pytest.raises(ValueError, match="lower < upper"):
        SignedDistanceField(box_mesh, TEST_CONFIG, bounds_m[::-1])
    with pytest.raises(ValueError, match="bounds_m"):
        SignedDistanceField(box_mesh, TEST_CONFIG, np.zeros((3, 2)))


def test_wrench_sign_is_right_where_the_pseudonormal_test_fails():
    # In the plane of the wrench's +y face, just above a jaw tip: libigl's pseudonormal sign
    # puts the point 1 mm *inside*; the winding number gets it right.
    from tacgraph_gym.sim.objects import load_object

    mesh = load_object("wrench").mesh
    points_m = np.array([[0.0055, 0.003, 0.116], [0.001, 0.003, 0.117]])
    exact_m = ExactSignedDistance(mesh).value(points_m)
    assert np.all(exact_m > 0.001)
    grid = SignedDistanceField(mesh, SdfConfig(voxel_m=0.001, padding_m=0.003))
    assert np.all(grid.value(points_m) > 0.0009)


@pytest.mark.parametrize("name", ["rectangle", "cylinder", "wrench", "screwdriver"])
def test_brute_force_and_libigl_agree_near_every_surface(name, monkeypatch):
    # Small queries take the compiled brute-force path, large ones libigl's AABB tree: the
    # two must agree in value, gradient and sign right at the surface, where sign is hardest.
    from tacgraph_gym.sim.objects import load_object

    mesh = load_object(name).mesh
    exact = ExactSignedDistance(mesh)
    rng = np.random.default_rng(3)
    surface_m = np.asarray(mesh.sample(500, seed=0))
    points_m = np.vstack([surface_m + rng.normal(0, s, surface_m.shape) for s in (1e-5, 1e-3)])
    brute_value_m, brute_gradient = exact.value_and_gradient(points_m[:10])
    monkeypatch.setattr(sdf, "_BRUTE_FORCE_PAIRS", 0)
    igl_value_m, igl_gradient = exact.value_and_gradient(points_m)
    np.testing.assert_allclose(brute_value_m, igl_value_m[:10], rtol=0, atol=1e-12)
    monkeypatch.setattr(sdf, "_BRUTE_FORCE_PAIRS", 10**9)
    brute_value_m, brute_gradient = exact.value_and_gradient(points_m)
    np.testing.assert_allclose(brute_value_m, igl_value_m, rtol=0, atol=1e-12)
    np.testing.assert_allclose(brute_gradient, igl_gradient, rtol=0, atol=1e-9)
    assert (igl_value_m < 0).sum() > 100 and (igl_value_m > 0).sum() > 100


def test_empty_input_returns_empty_arrays(box_mesh, box_grid):
    for evaluator in (box_grid, ExactSignedDistance(box_mesh)):
        value_m, gradient = evaluator.value_and_gradient(np.zeros((0, 3)))
        assert value_m.shape == (0,) and gradient.shape == (0, 3)
        assert evaluator.value(np.zeros((0, 3))).shape == (0,)


@pytest.mark.parametrize(
    "points, match",
    [
        ([[0.0, np.nan, 0.0]], "NaN"),
        ([[np.inf, 0.0, 0.0]], "NaN or inf"),
        (np.zeros((4, 2)), "shape"),
        (np.zeros(3), "shape"),
        ([["a", "b", "c"]], "numeric"),
    ],
)
def test_bad_points_raise(box_mesh, box_grid, points, match):
    for evaluator in (box_grid, ExactSignedDistance(box_mesh)):
        with pytest.raises(ValueError, match=match):
            evaluator.value(points)
        with pytest.raises(ValueError, match=match):
            evaluator.value_and_gradient(points)


def test_bad_meshes_raise(box_mesh):
    open_box = box_mesh.copy()
    open_box.update_faces(np.arange(len(open_box.faces)) != 0)
    inside_out = box_mesh.copy()
    inside_out.invert()
    cases = [
        (open_box, "fill_holes"),
        (trimesh.Trimesh(), "empty"),
        (inside_out, "inside out"),
        ("box.stl", "trimesh.Trimesh"),
    ]
    for mesh, match in cases:
        for build in (ExactSignedDistance, SignedDistanceField, signed_distance_field):
            with pytest.raises(ValueError, match=match):
                build(mesh)


def test_bad_configs_raise(box_mesh):
    with pytest.raises(ValueError, match="voxel_m"):
        SdfConfig(voxel_m=0.0)
    with pytest.raises(ValueError, match="padding_m"):
        SdfConfig(padding_m=-0.001)
    with pytest.raises(ValueError, match="max_voxels"):
        SdfConfig(max_voxels=2.5)
    with pytest.raises(ValueError, match="max_voxels"):
        SignedDistanceField(box_mesh, SdfConfig(voxel_m=0.001, max_voxels=1000))


def test_cache_returns_the_same_grid_from_memory_and_disk(box_mesh, monkeypatch, _private_cache):
    first = signed_distance_field(box_mesh, TEST_CONFIG)
    assert signed_distance_field(box_mesh, TEST_CONFIG) is first
    files = list((_private_cache / "sdf").iterdir())
    assert [f.suffix for f in files] == [".npz"]

    def no_build(*args):
        raise AssertionError("the grid should come from the disk cache")

    monkeypatch.setattr(sdf, "_grid_values", no_build)
    clear_memory_cache()
    from_disk = signed_distance_field(box_mesh, TEST_CONFIG)
    assert from_disk is not first
    np.testing.assert_array_equal(from_disk.values_m, first.values_m)
    np.testing.assert_array_equal(from_disk.bounds_m, first.bounds_m)
    assert from_disk.mesh_hash == first.mesh_hash
    points_m = np.random.default_rng(9).uniform(-0.03, 0.03, (200, 3))
    for got, want in zip(
        from_disk.value_and_gradient(points_m), first.value_and_gradient(points_m), strict=True
    ):
        np.testing.assert_array_equal(got, want)


def test_cache_keys_on_the_config_and_bounds(box_mesh, _private_cache):
    signed_distance_field(box_mesh, TEST_CONFIG)
    coarse = signed_distance_field(box_mesh, SdfConfig(voxel_m=0.002, padding_m=0.005))
    assert coarse.config.voxel_m == 0.002
    signed_distance_field(box_mesh, TEST_CONFIG, np.array([[-0.03] * 3, [0.03] * 3]))
    assert len(list((_private_cache / "sdf").glob("*.npz"))) == 3


@pytest.mark.parametrize("damage", ["garbage", "truncated", "wrong_shape"])
def test_a_corrupt_cache_file_is_recomputed(box_mesh, _private_cache, damage):
    first = signed_distance_field(box_mesh, TEST_CONFIG)
    (path,) = (_private_cache / "sdf").glob("*.npz")
    if damage == "garbage":
        path.write_bytes(b"not an npz file")
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[:1000])
    else:
        with path.open("wb") as handle:
            np.savez(handle, values_m=np.zeros((2, 2, 2), np.float32))
    clear_memory_cache()
    recomputed = signed_distance_field(box_mesh, TEST_CONFIG)
    np.testing.assert_array_equal(recomputed.values_m, first.values_m)
    with np.load(path) as data:
        np.testing.assert_array_equal(data["values_m"], first.values_m)
    assert not list((_private_cache / "sdf").glob("*.tmp"))


def test_a_search_started_at_any_face_finds_the_same_distance():
    # The compiled brute force tried from a hint (h2's samples start at the face closest to
    # them a moment before) must give what the plain search gives, whatever the hint.
    from tacgraph_gym.sim.objects import load_object

    mesh = load_object("rectangle").mesh
    exact = ExactSignedDistance(mesh)
    mesh_arrays = exact.kernel_arrays(1)
    rng = np.random.default_rng(5)
    surface_m = np.asarray(mesh.sample(300, seed=2))
    points_m = np.vstack([surface_m + rng.normal(0, s, surface_m.shape) for s in (1e-5, 2e-3)])
    value_m, gradient = exact.value_and_gradient(points_m)
    closest = sdf_kernels.mesh_closest_faces(tuple(mesh_arrays), points_m)
    for first_faces in (closest, rng.integers(0, len(mesh.faces), len(points_m))):
        hinted_m, hinted_gradient = np.empty(len(points_m)), np.empty((len(points_m), 3))
        found = np.empty(len(points_m), dtype=np.int64)
        sdf_kernels.mesh_signed_distance_from(
            tuple(mesh_arrays), points_m, first_faces, hinted_m, hinted_gradient, found
        )
        np.testing.assert_allclose(hinted_m, value_m, rtol=0, atol=1e-15)
        # The face it reports is at that distance (a tie may name another face than the plain
        # search's).
        np.testing.assert_allclose(
            np.linalg.norm(
                trimesh.triangles.closest_point(mesh.triangles[found], points_m) - points_m,
                axis=1,
            ),
            np.abs(value_m),
            rtol=0,
            atol=1e-12,
        )
        np.testing.assert_allclose(hinted_gradient, gradient, rtol=0, atol=1e-9)
    # The closest face is the one at the distance found.
    triangles = mesh.triangles[closest]
    face_distance_m = np.linalg.norm(
        trimesh.triangles.closest_point(triangles, points_m) - points_m, axis=1
    )
    np.testing.assert_allclose(face_distance_m, np.abs(value_m), rtol=0, atol=1e-12)
    assert exact.kernel_arrays(10**6) is None  # libigl's territory: no brute-force arrays


def test_the_on_grid_evaluation_is_the_grid_on_it_and_infinite_off_it(box_grid):
    rng = np.random.default_rng(8)
    lower_m, upper_m = box_grid.bounds_m
    points_m = rng.uniform(lower_m - 0.01, upper_m + 0.01, (400, 3))
    on = np.all((points_m >= lower_m) & (points_m <= upper_m), axis=1)
    assert 50 < on.sum() < 350
    value_m, gradient = box_grid.evaluate_on_grid(points_m)
    want_m, want_gradient = box_grid.value_and_gradient(points_m[on])
    np.testing.assert_array_equal(value_m[on], want_m)
    np.testing.assert_array_equal(gradient[on], want_gradient)
    assert np.all(value_m[~on] == np.inf) and not gradient[~on].any()


@pytest.mark.parametrize("name", ["environment", "rectangle", "wrench", "screwdriver"])
def test_the_pseudonormal_sign_agrees_with_the_winding_number_at_edges_and_corners(name):
    # Points near vertices and edge midpoints, where the closest feature is an edge or a
    # vertex and the brute force takes its sign from their pseudonormals.
    import igl

    from tacgraph_gym.sim.objects import load_object
    from tacgraph_gym.sim.world import TactileWorld, WorldConfig

    if name == "environment":
        with TactileWorld(WorldConfig(object="rectangle")) as world:
            mesh = world.environment.mesh
    else:
        mesh = load_object(name).mesh
    rng = np.random.default_rng(21)
    edges = mesh.vertices[mesh.edges_unique].mean(axis=1)
    anchors = np.vstack([mesh.vertices, edges])
    anchors = anchors[rng.choice(len(anchors), min(len(anchors), 600), replace=False)]
    points_m = np.vstack(
        [anchors + rng.normal(0, scale, anchors.shape) for scale in (2e-4, 1e-3, 3e-3)]
    )
    exact = ExactSignedDistance(mesh)
    mesh_arrays = exact.kernel_arrays(1)
    feature_normals = mesh_arrays.feature_normals
    value_m = np.empty(len(points_m))
    sdf_kernels.mesh_signed_distance(tuple(mesh_arrays), points_m, value_m, np.zeros((0, 3)))
    inside = igl.winding_number(np.asarray(mesh.vertices), np.asarray(mesh.faces), points_m) > 0.5
    np.testing.assert_array_equal(value_m < 0, inside)
    assert 0.2 < inside.mean() < 0.8
    # Unit pseudonormals, the face normal last.
    np.testing.assert_allclose(np.linalg.norm(feature_normals, axis=2), 1.0, atol=1e-9)
    np.testing.assert_allclose(feature_normals[:, 6], mesh.face_normals, atol=1e-12)
