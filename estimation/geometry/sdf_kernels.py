"""Compiled (numba) kernels behind :mod:`estimation.geometry.sdf`'s evaluators.

The factor graph asks for signed distances at a few points at a time, thousands of times per
episode: h3 at one contact point, h2 at tens of object samples. At that size vectorised numpy
and libigl cost a fixed overhead per call many times the arithmetic; these loops cost little
more than the arithmetic, so the SDF is not the estimator's bottleneck (profile:
``tacgraph bench``).

The kernels take an SDF's arrays as one of two named tuples, :class:`GridArrays` (the
object's grid) and :class:`MeshArrays` (a mesh for the exact brute force), which
:meth:`~estimation.geometry.sdf.SignedDistanceField.kernel_arrays` and
:meth:`~estimation.geometry.sdf.ExactSignedDistance.kernel_arrays` return. Python passes
them as plain tuples of the same fields (``tuple(grid)``), which numba dispatches faster than
named ones, and a kernel that reads the fields names them again first
(``grid = GridArrays(*grid)``). The kernels are compiled on first use and cached on disk
(:func:`estimation.compiled.njit`).

Conventions: points (N, 3) float64 in the SDF's frame, m; distances negative inside.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from estimation import compiled

_FOUR_PI = 4.0 * math.pi
#: The feature index of a face's interior (0-2 its vertices, 3-5 its edges ab, bc, ca).
FACE_INTERIOR = 6


class GridArrays(NamedTuple):
    """A regular grid of signed distances, as the trilinear kernels take it (read-only).

    Attributes:
        flat_values: (nx * ny * nz,) float32 grid values, C order, m.
        strides: (2,) int64 index strides of x and y (z's is 1).
        last_cell: (3,) int64 index of the last cell along each axis.
        last_node: (3,) float64 index of the last node along each axis.
        origin_m: (3,) float64 position of node (0, 0, 0), m.
        inv_voxel: 1 / voxel size, 1/m.
    """

    flat_values: np.ndarray
    strides: np.ndarray
    last_cell: np.ndarray
    last_node: np.ndarray
    origin_m: np.ndarray
    inv_voxel: float


class MeshArrays(NamedTuple):
    """A watertight mesh, as the brute-force kernels take it (read-only).

    Attributes:
        vertices_m: (V, 3) float64 vertices, m.
        faces: (F, 3) int64 vertex indices, outward winding.
        feature_normals: (F, 7, 3) float64 unit normals per face: the pseudonormals of its
            vertices a, b, c and of its edges ab, bc, ca, then its own outward normal
            (:func:`estimation.geometry.sdf.feature_normals`).
        on_surface_m: Distance under which a point counts as on the surface, where the
            closest face's normal is the gradient, m.
    """

    vertices_m: np.ndarray
    faces: np.ndarray
    feature_normals: np.ndarray
    on_surface_m: float


@compiled.njit
def trilinear(grid, points_m, out_value, out_gradient, on_grid):
    """Trilinear interpolation of a grid and its exact gradient, at the points on the grid.

    Args:
        grid: The grid (:class:`GridArrays`, or the plain tuple of its fields).
        points_m: (N, 3) query points.
        out_value: (N,) written with the interpolated value where on the grid.
        out_gradient: (N, 3) written with its gradient, 1 (m/m), or a (0, 3) array to skip.
        on_grid: (N,) bool, written: whether each point lies on the grid (the others are left
            for the caller's exact fallback).

    Returns:
        The number of points on the grid.
    """
    grid = GridArrays(*grid)
    with_gradient = out_gradient.shape[0] > 0
    origin_m, last_node, inv_voxel = grid.origin_m, grid.last_node, grid.inv_voxel
    count = 0
    for n in range(points_m.shape[0]):
        gx = (points_m[n, 0] - origin_m[0]) * inv_voxel
        gy = (points_m[n, 1] - origin_m[1]) * inv_voxel
        gz = (points_m[n, 2] - origin_m[2]) * inv_voxel
        inside = (
            gx >= 0.0
            and gy >= 0.0
            and gz >= 0.0
            and gx <= last_node[0]
            and gy <= last_node[1]
            and gz <= last_node[2]
        )
        on_grid[n] = inside
        if not inside:
            continue
        count += 1
        _interpolate(grid, gx, gy, gz, n, out_value, out_gradient, with_gradient)
    return count


@compiled.njit(inline="always")
def _interpolate(grid, gx, gy, gz, n, out_value, out_gradient, with_gradient):
    """Writes the trilinear value (and gradient) at grid coordinates (gx, gy, gz) to row n.

    The coordinates lie on the grid; the gradient goes to ``out_gradient[n]`` where
    ``with_gradient``.
    """
    value, d_dx, d_dy, d_dz = trilinear_at(grid, gx, gy, gz)
    out_value[n] = value
    if with_gradient:
        out_gradient[n, 0] = d_dx
        out_gradient[n, 1] = d_dy
        out_gradient[n, 2] = d_dz


@compiled.njit(inline="always")
def trilinear_at(grid, gx, gy, gz):
    """The trilinear value at grid coordinates (gx, gy, gz) on the grid, and its gradient.

    Returns:
        The value (m) and its derivatives along x, y and z (per m), as four floats; inlined
        into a kernel, the derivatives cost nothing where the kernel does not use them.
    """
    flat_values, strides, last_cell, inv_voxel = (
        grid.flat_values, grid.strides, grid.last_cell, grid.inv_voxel
    )  # fmt: skip
    # g >= 0, so truncation is floor; the last node belongs to the last cell.
    ix = min(int(gx), last_cell[0])
    iy = min(int(gy), last_cell[1])
    iz = min(int(gz), last_cell[2])
    tx, ty, tz = gx - ix, gy - iy, gz - iz
    base = ix * strides[0] + iy * strides[1] + iz
    c000 = np.float64(flat_values[base])
    c001 = np.float64(flat_values[base + 1])
    c010 = np.float64(flat_values[base + strides[1]])
    c011 = np.float64(flat_values[base + strides[1] + 1])
    c100 = np.float64(flat_values[base + strides[0]])
    c101 = np.float64(flat_values[base + strides[0] + 1])
    c110 = np.float64(flat_values[base + strides[0] + strides[1]])
    c111 = np.float64(flat_values[base + strides[0] + strides[1] + 1])
    # Along z, then y, then x (the same order as the numpy reference).
    s00, s01, s10, s11 = c001 - c000, c011 - c010, c101 - c100, c111 - c110
    z00, z01, z10, z11 = c000 + tz * s00, c010 + tz * s01, c100 + tz * s10, c110 + tz * s11
    y0_step, y1_step = z01 - z00, z11 - z10
    y0, y1 = z00 + ty * y0_step, z10 + ty * y1_step
    sz0 = s00 + ty * (s01 - s00)
    sz1 = s10 + ty * (s11 - s10)
    return (
        y0 + tx * (y1 - y0),
        (y1 - y0) * inv_voxel,
        (y0_step + tx * (y1_step - y0_step)) * inv_voxel,
        (sz0 + tx * (sz1 - sz0)) * inv_voxel,
    )


@compiled.njit
def trilinear_bounded(grid, points_m, out_value, out_gradient):
    """:func:`trilinear` with an upper bound off the grid, so that every point gets a value.

    Off the grid the value is the one at the nearest point of the grid's box plus the
    distance to it, and the gradient that bound's: the box's, zeroed along the faces the
    point is beyond, plus the unit vector from the nearest point. Arguments as
    :func:`trilinear`'s, without ``on_grid``.
    """
    grid = GridArrays(*grid)
    with_gradient = out_gradient.shape[0] > 0
    origin_m, last_node, inv_voxel = grid.origin_m, grid.last_node, grid.inv_voxel
    voxel_m = 1.0 / inv_voxel
    for n in range(points_m.shape[0]):
        gx, bx = _clamp((points_m[n, 0] - origin_m[0]) * inv_voxel, last_node[0], voxel_m)
        gy, by = _clamp((points_m[n, 1] - origin_m[1]) * inv_voxel, last_node[1], voxel_m)
        gz, bz = _clamp((points_m[n, 2] - origin_m[2]) * inv_voxel, last_node[2], voxel_m)
        _interpolate(grid, gx, gy, gz, n, out_value, out_gradient, with_gradient)
        distance = math.sqrt(bx * bx + by * by + bz * bz)
        if distance > 0.0:
            out_value[n] += distance
            if with_gradient:
                if bx != 0.0:
                    out_gradient[n, 0] = bx / distance
                if by != 0.0:
                    out_gradient[n, 1] = by / distance
                if bz != 0.0:
                    out_gradient[n, 2] = bz / distance


@compiled.njit(inline="always")
def _clamp(g, last, voxel_m):
    """A grid coordinate clamped to [0, last], and how far beyond that it was, m (signed)."""
    if g < 0.0:
        return 0.0, g * voxel_m
    if g > last:
        return last, (g - last) * voxel_m
    return g, 0.0


@compiled.njit(inline="always")
def _closest_on_triangle(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz):
    """Closest point on triangle abc to p, and the feature it lies on.

    Ericson, Real-Time Collision Detection, 5.1.5. The feature is 0, 1, 2 for the vertices
    a, b, c; 3, 4, 5 for the edges ab, bc, ca; 6 for the face's interior (``FACE_INTERIOR``).
    """
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return ax, ay, az, 0
    bpx, bpy, bpz = px - bx, py - by, pz - bz
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return bx, by, bz, 1
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        return ax + v * abx, ay + v * aby, az + v * abz, 3
    cpx, cpy, cpz = px - cx, py - cy, pz - cz
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return cx, cy, cz, 2
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return ax + w * acx, ay + w * acy, az + w * acz, 5
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return bx + w * (cx - bx), by + w * (cy - by), bz + w * (cz - bz), 4
    denominator = 1.0 / (va + vb + vc)
    v = vb * denominator
    w = vc * denominator
    return ax + abx * v + acx * w, ay + aby * v + acy * w, az + abz * v + acz * w, FACE_INTERIOR


@compiled.njit(inline="always")
def _solid_angle(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz):
    """Signed solid angle of triangle abc seen from p (Van Oosterom and Strackee, 1983)."""
    ax, ay, az = ax - px, ay - py, az - pz
    bx, by, bz = bx - px, by - py, bz - pz
    cx, cy, cz = cx - px, cy - py, cz - pz
    la = math.sqrt(ax * ax + ay * ay + az * az)
    lb = math.sqrt(bx * bx + by * by + bz * bz)
    lc = math.sqrt(cx * cx + cy * cy + cz * cz)
    triple = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
    dot_ab = ax * bx + ay * by + az * bz
    dot_ac = ax * cx + ay * cy + az * cz
    dot_bc = bx * cx + by * cy + bz * cz
    return 2.0 * math.atan2(triple, la * lb * lc + dot_ab * lc + dot_ac * lb + dot_bc * la)


@compiled.njit
def mesh_signed_distance(mesh, points_m, out_value, out_gradient):
    """Exact signed distance to a watertight mesh by brute force over its faces.

    The sign is that of (x - closest) along the closest feature's normal: the face's, or the
    angle-weighted pseudonormal of an edge or a vertex (Bærentzen and Aanæs, "Signed distance
    computation using the angle weighted pseudonormal", 2005: exact for a closed manifold).
    Where that projection is under half the distance (a sharp feature, or rounding) or the
    point is on the surface, the generalised winding number decides (inside above 1/2), as
    in :class:`estimation.geometry.sdf.ExactSignedDistance`: exact too, but a pass over every
    face, so it is the fallback. The gradient is ``sign (x - closest) / |x - closest|``, or
    the closest face's normal within ``mesh.on_surface_m`` of the surface. O(N F): for
    meshes of a few dozen faces.

    Args:
        mesh: The mesh (:class:`MeshArrays`, or the plain tuple of its fields).
        points_m: (N, 3) query points.
        out_value: (N,) written: signed distances, m.
        out_gradient: (N, 3) written: unit gradients, or a (0, 3) array to skip.
    """
    first_faces = np.zeros(points_m.shape[0], dtype=np.int64)
    no_faces = np.zeros(0, dtype=np.int64)
    mesh_signed_distance_from(mesh, points_m, first_faces, out_value, out_gradient, no_faces)


@compiled.njit
def mesh_signed_distance_from(mesh, points_m, first_faces, out_value, out_gradient, out_faces):
    """:func:`mesh_signed_distance` with each point's search started at a given face.

    Point n's faces are searched from ``first_faces[n]`` on (the one closest to it a moment
    before, say): the distance to the first face tried bounds the search, and the plane test
    then skips most of the others. The distances are the same whatever the start (a tie
    between faces goes to the one tried first). This is the one compiled body of the brute
    force, which the other mesh kernels call, so that numba compiles it once.

    Args:
        mesh: The mesh (:class:`MeshArrays`, or the plain tuple of its fields).
        points_m: (N, 3) query points.
        first_faces: (N,) int64 face each point's search starts at.
        out_value: (N,) written: signed distances, m; or a (0,) array to compute the faces
            only.
        out_gradient: (N, 3) written: unit gradients, or a (0, 3) array to skip.
        out_faces: (N,) int64 written: each point's closest face, or a (0,) array to skip.
    """
    mesh = MeshArrays(*mesh)
    for n in range(points_m.shape[0]):
        face = _point_signed_distance(mesh, points_m, n, first_faces[n], out_value, out_gradient)
        if out_faces.shape[0] > 0:
            out_faces[n] = face


@compiled.njit
def mesh_closest_faces(mesh, points_m):
    """The index of the face closest to each (N, 3) point: (N,) int64 (the first of ties).

    ``mesh`` as :func:`mesh_signed_distance` takes it.
    """
    count = points_m.shape[0]
    closest = np.empty(count, dtype=np.int64)
    mesh_signed_distance_from(mesh, points_m, np.zeros(count, dtype=np.int64), np.zeros(0),
                              np.zeros((0, 3)), closest)  # fmt: skip
    return closest


@compiled.njit(inline="always")
def _face_distance(vertices_m, faces, f, px, py, pz):
    """Squared distance from p to face f, its closest point and the feature it lies on."""
    a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
    x, y, z, feature = _closest_on_triangle(
        px, py, pz,
        vertices_m[a, 0], vertices_m[a, 1], vertices_m[a, 2],
        vertices_m[b, 0], vertices_m[b, 1], vertices_m[b, 2],
        vertices_m[c, 0], vertices_m[c, 1], vertices_m[c, 2],
    )  # fmt: skip
    return (px - x) ** 2 + (py - y) ** 2 + (pz - z) ** 2, x, y, z, feature


@compiled.njit(inline="always")
def _closest_face(mesh, points_m, n, first_face):
    """(squared distance, face, feature, closest point) of point n.

    The faces are searched in turn from ``first_face`` on.
    """
    vertices_m, faces, feature_normals = mesh.vertices_m, mesh.faces, mesh.feature_normals
    px, py, pz = points_m[n, 0], points_m[n, 1], points_m[n, 2]
    best, best_face, best_feature = np.inf, first_face, FACE_INTERIOR
    qx = qy = qz = 0.0
    count = faces.shape[0]
    for k in range(count):
        f = first_face + k
        if f >= count:
            f -= count
        # The distance to a face is at least that to its plane: skip faces that cannot be
        # closer than the best so far (most of them, near a large flat face).
        a = faces[f, 0]
        plane = (
            (px - vertices_m[a, 0]) * feature_normals[f, FACE_INTERIOR, 0]
            + (py - vertices_m[a, 1]) * feature_normals[f, FACE_INTERIOR, 1]
            + (pz - vertices_m[a, 2]) * feature_normals[f, FACE_INTERIOR, 2]
        )
        if plane * plane >= best:
            continue
        squared, x, y, z, feature = _face_distance(vertices_m, faces, f, px, py, pz)
        if squared < best:
            best, best_face, best_feature, qx, qy, qz = squared, f, feature, x, y, z
    return best, best_face, best_feature, qx, qy, qz


@compiled.njit(inline="always")
def _point_signed_distance(mesh, points_m, n, first_face, out_value, out_gradient):
    """Writes point n's signed distance (and gradient) and returns its closest face.

    With an empty ``out_value`` it only finds the face.
    """
    vertices_m, faces, feature_normals = mesh.vertices_m, mesh.faces, mesh.feature_normals
    on_surface_m = mesh.on_surface_m
    px, py, pz = points_m[n, 0], points_m[n, 1], points_m[n, 2]
    best, best_face, feature, qx, qy, qz = _closest_face(mesh, points_m, n, first_face)
    if out_value.shape[0] == 0:  # only the face asked for
        return best_face
    distance = math.sqrt(best)
    # Along the closest feature's normal (for a face's interior p - q is that normal times
    # the distance, so this always decides there).
    side = (
        (px - qx) * feature_normals[best_face, feature, 0]
        + (py - qy) * feature_normals[best_face, feature, 1]
        + (pz - qz) * feature_normals[best_face, feature, 2]
    )
    if distance >= on_surface_m and abs(side) >= 0.5 * distance:
        sign = -1.0 if side < 0.0 else 1.0
    else:  # a sharp feature, or on the surface: the generalised winding number
        winding = 0.0
        for f in range(faces.shape[0]):
            a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
            winding += _solid_angle(
                px, py, pz,
                vertices_m[a, 0], vertices_m[a, 1], vertices_m[a, 2],
                vertices_m[b, 0], vertices_m[b, 1], vertices_m[b, 2],
                vertices_m[c, 0], vertices_m[c, 1], vertices_m[c, 2],
            )  # fmt: skip
        sign = -1.0 if winding / _FOUR_PI > 0.5 else 1.0
    out_value[n] = sign * distance
    if out_gradient.shape[0] > 0:
        if distance < on_surface_m:
            for k in range(3):
                out_gradient[n, k] = feature_normals[best_face, FACE_INTERIOR, k]
        else:
            scale = sign / distance
            out_gradient[n, 0] = (px - qx) * scale
            out_gradient[n, 1] = (py - qy) * scale
            out_gradient[n, 2] = (pz - qz) * scale
    return best_face
