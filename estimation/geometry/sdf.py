"""Signed distance to a watertight mesh, with analytic gradients, for the factor graph.

Two evaluators share one interface (``value`` and ``value_and_gradient`` on (N, 3) points in
the mesh's frame, m; negative inside, positive outside):

- :class:`SignedDistanceField`: exact signed distances sampled on a regular grid and
  trilinearly interpolated; the gradient is the exact derivative of that interpolant. Points
  off the grid fall back to the exact distance. Used for the grasped object, whose SDF is
  evaluated at thousands of points per step. Build it through :func:`signed_distance_field`,
  which caches grids in memory and on disk.
- :class:`ExactSignedDistance`: the exact distance, by compiled brute force over the faces
  for small queries (:mod:`estimation.geometry.sdf_kernels`) and from a libigl AABB tree for large
  ones. Used for the environment: it has few faces, so it is fast, and unlike a grid it keeps
  the plate's and the step's edges sharp.

Signs come from the generalised winding number, not from libigl's pseudonormal test, which
puts some grid nodes in the plane of a side face on the wrong side of a mesh whose faces meet
at sharp angles (the built-in wrench's jaw); the winding number is exact for a watertight
mesh.

Grid values are stored as float32: a signed distance under 0.1 m rounds by at most 4e-9 m,
far below the 1e-6 m the factors resolve, and it halves memory (4 bytes per grid node) and
cache traffic. Interpolation runs in float64.

Evaluators are read-only after construction (their arrays are flagged read-only), so one can
serve several threads; libigl parallelises large queries itself. The in-memory cache is
guarded by a lock.
"""

from __future__ import annotations

import hashlib
import threading
import warnings
import zipfile
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import igl
import numpy as np
import trimesh

from estimation.cache import atomic_write, cache_dir
from estimation.config_checks import check_fields
from estimation.geometry import sdf_kernels
from estimation.geometry.sdf_kernels import GridArrays, MeshArrays
from estimation.validate import check_finite, check_int, check_positive

# Bump when the cached grid's layout or the way it is computed changes.
_CACHE_FORMAT = 1
# Closer than this to the surface, (x - closest) / |x - closest| is noise: use the face normal.
_ON_SURFACE_M = 1e-9
# Grid nodes per libigl call while building, to bound the memory of the temporary arrays.
_BUILD_CHUNK_NODES = 500_000
# Up to this many point-face pairs, the compiled brute force is faster than libigl's AABB tree
# and winding number, whose fixed cost per call dominates small queries.
_BRUTE_FORCE_PAIRS = 20_000

_MEMORY_CACHE: dict[str, SignedDistanceField] = {}
_MEMORY_CACHE_LOCK = threading.Lock()


@dataclass(frozen=True)
class SdfConfig:
    """How the grid of a :class:`SignedDistanceField` is laid out. Lengths in m.

    Attributes:
        voxel_m: Spacing of the grid nodes.
        padding_m: The grid covers the mesh's bounds grown by this on every side (unless
            explicit bounds are given).
        max_voxels: The most grid nodes allowed (4 bytes each); more raises ValueError.
    """

    voxel_m: float = 0.0005
    padding_m: float = 0.01
    max_voxels: int = 6_000_000

    def __post_init__(self):
        check_fields(self)  # every field's type (estimation.config_checks)
        check_positive("SdfConfig.voxel_m", self.voxel_m)
        if check_finite("SdfConfig.padding_m", self.padding_m, ()) < 0.0:
            raise ValueError(f"SdfConfig.padding_m must be >= 0, got {self.padding_m}")
        check_int("SdfConfig.max_voxels", self.max_voxels, minimum=8)


class _TrustedEvaluation(ABC):
    """The unchecked entry point both SDFs share (each defines ``_evaluate``)."""

    def evaluate_trusted(
        self, points_m: np.ndarray, with_gradient: bool = True
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """``value_and_gradient`` without the input checks.

        For the factors' inner loops, which call it thousands of times per episode on points
        they computed, where the checks would cost a good part of a factor's evaluation.

        Args:
            points_m: Finite, C-contiguous (N, 3) float64 points, mesh frame, m.
            with_gradient: Whether to compute the gradients.

        Returns:
            (N,) signed distances, m, and the (N, 3) gradients (None without
            ``with_gradient``).
        """
        return self._evaluate(points_m, with_gradient)

    @abstractmethod
    def _evaluate(
        self, points_m: np.ndarray, with_gradient: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Signed distances and (where ``with_gradient``) gradients at checked points."""


class ExactSignedDistance(_TrustedEvaluation):
    """Exact signed distance to a watertight mesh (winding-number sign).

    The gradient is ``sign * (x - closest) / |x - closest|``; within 1e-9 m of the surface it
    is the outward normal of the closest face. Queries of up to ``_BRUTE_FORCE_PAIRS``
    point-face pairs run a compiled loop over the faces
    (:func:`estimation.geometry.sdf_kernels.mesh_signed_distance`), larger ones libigl's AABB
    tree and winding number.

    Args:
        mesh: Watertight, consistently wound, outward-facing mesh, m. Copied.

    Raises:
        ValueError: If the mesh is empty, not watertight or inside out.
    """

    def __init__(self, mesh: trimesh.Trimesh):
        _check_mesh(mesh)
        self._vertices_m = _read_only(np.array(mesh.vertices, dtype=np.float64, order="C"))
        self._faces = _read_only(np.array(mesh.faces, dtype=np.int64, order="C"))
        self._feature_normals = _read_only(feature_normals(mesh))
        self._mesh_arrays = MeshArrays(
            self._vertices_m, self._faces, self._feature_normals, _ON_SURFACE_M
        )
        self._mesh_fields = tuple(self._mesh_arrays)  # as the kernels are called
        self._tree = igl.AABB()
        self._tree.init(self._vertices_m, self._faces)

    def value(self, points_m: np.ndarray) -> np.ndarray:
        """Signed distances, (N,) m, of (N, 3) points in the mesh's frame, m."""
        points_m = _check_points(points_m)
        return self._evaluate(points_m, with_gradient=False)[0]

    def kernel_arrays(self, point_count: int) -> MeshArrays | None:
        """The mesh as the compiled brute force takes it, for queries of ``point_count`` points.

        Returns:
            The arrays :meth:`value` passes to
            :func:`estimation.geometry.sdf_kernels.mesh_signed_distance`, or None where
            :meth:`value` takes libigl for that many points.
        """
        if point_count * len(self._faces) > _BRUTE_FORCE_PAIRS:
            return None
        return self._mesh_arrays

    def value_and_gradient(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distances, (N,) m, and their unit gradients, (N, 3), mesh frame."""
        points_m = _check_points(points_m)
        return cast(tuple[np.ndarray, np.ndarray], self._evaluate(points_m, with_gradient=True))

    def _evaluate(
        self, points_m: np.ndarray, with_gradient: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        if len(points_m) == 0:
            return np.zeros(0), np.zeros((0, 3))
        if len(points_m) * len(self._faces) <= _BRUTE_FORCE_PAIRS:
            value_m = np.empty(len(points_m))
            gradient = np.empty((len(points_m) if with_gradient else 0, 3))
            sdf_kernels.mesh_signed_distance(self._mesh_fields, points_m, value_m, gradient)
            return value_m, gradient if with_gradient else None
        squared_m2, face, closest_m = self._tree.squared_distance(
            self._vertices_m, self._faces, points_m
        )
        distance_m = np.sqrt(squared_m2)
        inside = igl.winding_number(self._vertices_m, self._faces, points_m) > 0.5
        sign = np.where(inside, -1.0, 1.0)
        value_m = sign * distance_m
        if not with_gradient:
            return value_m, None
        on_surface = distance_m < _ON_SURFACE_M
        scale = sign / np.where(on_surface, 1.0, distance_m)
        gradient = (points_m - closest_m) * scale[:, None]
        if on_surface.any():
            gradient[on_surface] = self._feature_normals[
                face[on_surface], sdf_kernels.FACE_INTERIOR
            ]
        return value_m, gradient


class SignedDistanceField(_TrustedEvaluation):
    """Signed distances on a regular grid, trilinearly interpolated; exact off the grid.

    Inside a cell the value is the trilinear interpolant of the 8 corner distances and the
    gradient is its exact derivative (so it is continuous in value, not in gradient, across
    cell faces, and rounds the SDF within a voxel of a sharp edge). Prefer
    :func:`signed_distance_field`, which caches the grid; this constructor always computes it,
    which takes seconds for the built-in objects at 0.5 mm.

    Args:
        mesh: Watertight, consistently wound, outward-facing mesh, m. Copied for the exact
            fallback.
        config: Grid spacing, padding and size limit.
        bounds_m: (2, 3) [lower, upper] corners of the region to cover, mesh frame, m;
            default the mesh bounds grown by ``config.padding_m``.

    Attributes:
        bounds_m: (2, 3) m, the grid's actual [lower, upper] corners: the lower one as asked,
            the upper one rounded up to a whole number of voxels.
        mesh_hash: SHA-256 hex digest of the mesh's vertices and faces.
        config: The grid settings.

    Raises:
        ValueError: For a bad mesh (see :class:`ExactSignedDistance`), bad bounds, or a grid
            of more than ``config.max_voxels`` nodes.
    """

    def __init__(
        self,
        mesh: trimesh.Trimesh,
        config: SdfConfig = SdfConfig(),
        bounds_m: np.ndarray | None = None,
    ):
        self._setup(mesh, config, bounds_m)
        self._set_values(_grid_values(self._exact, self._origin_m, config.voxel_m, self._shape))

    @classmethod
    def _from_values(cls, mesh, config, bounds_m, values_m) -> SignedDistanceField:
        """A field over a grid computed before (read from the cache)."""
        field = cls.__new__(cls)
        field._setup(mesh, config, bounds_m)
        if values_m.shape != field._shape or values_m.dtype != np.float32:
            raise ValueError(f"grid {values_m.shape} {values_m.dtype}, want {field._shape} float32")
        field._set_values(values_m)
        return field

    def _setup(self, mesh, config: SdfConfig, bounds_m) -> None:
        self._exact = ExactSignedDistance(mesh)
        self.config = config
        self.mesh_hash = mesh_hash(mesh)
        lower_m, upper_m = _requested_bounds(mesh, config, bounds_m)
        self._shape = _grid_shape(lower_m, upper_m, config)
        self._origin_m = lower_m
        self._inv_voxel = 1.0 / config.voxel_m
        self._last_node = _read_only(np.array(self._shape, dtype=float) - 1.0)
        self._last_cell = _read_only(np.array(self._shape, dtype=np.int64) - 2)
        self.bounds_m = _read_only(np.stack([lower_m, lower_m + self._last_node * config.voxel_m]))
        _, stride_y, stride_z = self._shape
        self._strides = _read_only(np.array([stride_y * stride_z, stride_z], dtype=np.int64))

    def _set_values(self, values_m: np.ndarray) -> None:
        self._values_m = _read_only(np.ascontiguousarray(values_m, dtype=np.float32))
        self._grid_arrays = GridArrays(
            self._values_m.reshape(-1), self._strides, self._last_cell, self._last_node,
            self._origin_m, self._inv_voxel,
        )  # fmt: skip
        self._grid_fields = tuple(self._grid_arrays)  # as the kernels are called

    @property
    def values_m(self) -> np.ndarray:
        """The (nx, ny, nz) float32 grid, m, read-only.

        Node (i, j, k) is at ``bounds_m[0] + config.voxel_m * (i, j, k)``.
        """
        return self._values_m

    def kernel_arrays(self) -> GridArrays:
        """The grid as :func:`estimation.geometry.sdf_kernels.trilinear` takes it (read-only)."""
        return self._grid_arrays

    @property
    def nbytes(self) -> int:
        """Memory held by the grid, bytes."""
        return self._values_m.nbytes

    def value(self, points_m: np.ndarray) -> np.ndarray:
        """Signed distances, (N,) m, of (N, 3) points in the mesh's frame, m."""
        return self._evaluate(_check_points(points_m), with_gradient=False)[0]

    def value_and_gradient(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distances, (N,) m, and their gradients, (N, 3), about unit length."""
        points_m = _check_points(points_m)
        return cast(tuple[np.ndarray, np.ndarray], self._evaluate(points_m, with_gradient=True))

    def evaluate_bounded(
        self, points_m: np.ndarray, with_gradient: bool = True
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`evaluate_trusted` with a cheap bound off the grid in place of the exact distance.

        Off the grid the value is the one at the nearest point of the grid's box plus the
        distance to it. By the triangle inequality that is an upper bound, too large by at
        most twice the distance beyond the box (whose faces are ``config.padding_m`` or more
        from the mesh); the gradient is the bound's. For fits that treat such points as
        outliers anyway (ICP's Huber loss), where poor candidates put many points off the
        grid and the exact fallback would dominate the fit's time.

        Args:
            points_m: Finite, C-contiguous (N, 3) float64 points, mesh frame, m.
            with_gradient: Whether to compute the gradients.

        Returns:
            (N,) values, m, and the (N, 3) gradients (None without ``with_gradient``).
        """
        value_m = np.empty(len(points_m))
        gradient = np.empty((len(points_m) if with_gradient else 0, 3))
        sdf_kernels.trilinear_bounded(self._grid_fields, points_m, value_m, gradient)
        return value_m, gradient if with_gradient else None

    def evaluate_on_grid(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`evaluate_trusted` with +inf (and a zero gradient) off the grid.

        For a broad phase that only asks which points are near the mesh, in one compiled
        call: a point off a grid padded by ``config.padding_m`` is at least that far from the
        mesh.

        Args:
            points_m: Finite, C-contiguous (N, 3) float64 points, mesh frame, m.

        Returns:
            (N,) values, m, and (N, 3) gradients.
        """
        value_m = np.empty(len(points_m))
        gradient = np.empty((len(points_m), 3))
        on_grid = np.empty(len(points_m), dtype=bool)
        sdf_kernels.trilinear(self._grid_fields, points_m, value_m, gradient, on_grid)
        value_m[~on_grid] = np.inf
        gradient[~on_grid] = 0.0
        return value_m, gradient

    def _evaluate(
        self, points_m: np.ndarray, with_gradient: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        value_m = np.empty(len(points_m))
        gradient = np.empty((len(points_m) if with_gradient else 0, 3))
        on_grid = np.empty(len(points_m), dtype=bool)
        count = sdf_kernels.trilinear(self._grid_fields, points_m, value_m, gradient, on_grid)
        if count < len(points_m):
            off_grid = ~on_grid
            exact_value, exact_gradient = self._exact._evaluate(points_m[off_grid], with_gradient)
            value_m[off_grid] = exact_value
            if with_gradient:
                gradient[off_grid] = exact_gradient
        return value_m, gradient if with_gradient else None


def signed_distance_field(
    mesh: trimesh.Trimesh, config: SdfConfig = SdfConfig(), bounds_m: np.ndarray | None = None
) -> SignedDistanceField:
    """The :class:`SignedDistanceField` of ``mesh``, from the cache when it was built before.

    Grids are cached in memory for the life of the process (shared between callers: treat
    them as read-only) and on disk under ``$TACGRAPH_CACHE/sdf`` or
    ``~/.cache/tacgraph_gym/sdf``, keyed by the mesh hash, voxel, padding and bounds. A cache
    file is written to a temporary file and renamed, so it is never half written; one that
    cannot be read is recomputed and replaced.
    """
    _check_mesh(mesh)
    key = _cache_key(mesh_hash(mesh), config, bounds_m)
    with _MEMORY_CACHE_LOCK:
        cached = _MEMORY_CACHE.get(key)
    if cached is not None:
        return cached
    cache_path = cache_dir("sdf") / f"{key}.npz"
    field = _load_cached(cache_path, mesh, config, bounds_m)
    if field is None:
        field = SignedDistanceField(mesh, config, bounds_m)
        _save_cached(cache_path, field)
    with _MEMORY_CACHE_LOCK:
        return _MEMORY_CACHE.setdefault(key, field)


def feature_normals(mesh: trimesh.Trimesh) -> np.ndarray:
    """Each face's vertex, edge and face normals, for the brute force's sign test.

    The sign test is :func:`estimation.geometry.sdf_kernels.mesh_signed_distance`'s.

    A vertex's is the angle-weighted pseudonormal (its faces' normals weighted by their
    angles at it), an edge's the sum of its two faces' normals (Bærentzen and Aanæs, 2005);
    each unit length (zero for a degenerate one, which the sign test then passes to the
    winding number).

    Returns:
        (F, 7, 3) float64: per face, its vertices a, b, c, its edges ab, bc, ca, its face.
    """
    faces = np.asarray(mesh.faces, dtype=np.int64)
    normals = np.asarray(mesh.face_normals, dtype=np.float64)
    weighted = np.asarray(mesh.face_angles)[:, :, None] * normals[:, None, :]
    vertex = np.zeros((len(mesh.vertices), 3))
    np.add.at(vertex, faces.ravel(), weighted.reshape(-1, 3))
    edges = np.sort(np.stack([faces, np.roll(faces, -1, axis=1)], axis=2), axis=2).reshape(-1, 2)
    _, edge_index = np.unique(edges, axis=0, return_inverse=True)
    edge = np.zeros((edge_index.max() + 1, 3))
    np.add.at(edge, edge_index.ravel(), np.repeat(normals, 3, axis=0))
    out = np.concatenate(
        [vertex[faces], edge[edge_index].reshape(-1, 3, 3), normals[:, None, :]], axis=1
    )
    length = np.linalg.norm(out, axis=2, keepdims=True)
    return np.ascontiguousarray(np.divide(out, length, out=np.zeros_like(out), where=length > 0))


def clear_memory_cache() -> None:
    """Forgets the grids cached in memory (the disk cache stays)."""
    with _MEMORY_CACHE_LOCK:
        _MEMORY_CACHE.clear()


def mesh_hash(mesh: trimesh.Trimesh) -> str:
    """SHA-256 hex digest of the vertices (float64) and faces (int64); as the object cache."""
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(mesh.vertices, dtype="<f8").tobytes())
    digest.update(np.ascontiguousarray(mesh.faces, dtype="<i8").tobytes())
    return digest.hexdigest()


def _check_mesh(mesh) -> None:
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"mesh must be a trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise ValueError("mesh is empty: it has no faces")
    if not mesh.is_watertight:
        raise ValueError(
            "mesh is not watertight, so inside and outside are undefined; close it first, "
            "e.g. trimesh.repair.fill_holes(mesh) (check mesh.is_watertight afterwards)"
        )
    if not mesh.is_winding_consistent:
        raise ValueError(
            "mesh faces are not consistently wound; fix them with trimesh.repair.fix_normals(mesh)"
        )
    if mesh.volume <= 0.0:
        raise ValueError(
            f"mesh is inside out (volume {mesh.volume:.3e} m^3); flip it with mesh.invert()"
        )


def _check_points(points_m) -> np.ndarray:
    points_m = check_finite("points_m", points_m, (-1, 3))
    return np.ascontiguousarray(points_m)


def _read_only(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


def _requested_bounds(mesh, config: SdfConfig, bounds_m) -> tuple[np.ndarray, np.ndarray]:
    if bounds_m is None:
        lower_m = np.asarray(mesh.bounds[0], dtype=float) - config.padding_m
        upper_m = np.asarray(mesh.bounds[1], dtype=float) + config.padding_m
        return lower_m, upper_m
    lower_m, upper_m = check_finite("bounds_m", bounds_m, (2, 3)).copy()
    if np.any(upper_m <= lower_m):
        raise ValueError(f"bounds_m must be [lower, upper] with lower < upper, got {bounds_m}")
    return lower_m, upper_m


def _grid_shape(lower_m, upper_m, config: SdfConfig) -> tuple[int, int, int]:
    # The tolerance keeps an extent that is a whole number of voxels from growing a node.
    cells = np.ceil((upper_m - lower_m) / config.voxel_m - 1e-9).astype(int)
    nx, ny, nz = (int(n) + 1 for n in np.maximum(cells, 1))
    shape = nx, ny, nz
    count = nx * ny * nz
    if count > config.max_voxels:
        raise ValueError(
            f"the SDF grid would have {shape[0]}x{shape[1]}x{shape[2]} = {count:,} nodes "
            f"({4 * count / 1e6:.0f} MB), over SdfConfig.max_voxels = {config.max_voxels:,}; "
            "use a larger voxel_m, a smaller padding_m or bounds_m, raise max_voxels, or use "
            "ExactSignedDistance for meshes with few faces"
        )
    return shape


def _grid_values(exact: ExactSignedDistance, origin_m, voxel_m: float, shape) -> np.ndarray:
    """Exact signed distances at every grid node, (nx, ny, nz) float32, m."""
    nx, ny, nz = shape
    axes_m = [origin_m[i] + voxel_m * np.arange(n) for i, n in enumerate(shape)]
    y_m, z_m = np.meshgrid(axes_m[1], axes_m[2], indexing="ij")
    slab_yz_m = np.stack([y_m.ravel(), z_m.ravel()], axis=1)
    values_m = np.empty(shape, dtype=np.float32)
    slabs_per_call = max(1, _BUILD_CHUNK_NODES // (ny * nz))
    for start in range(0, nx, slabs_per_call):
        x_m = axes_m[0][start : start + slabs_per_call]
        points_m = np.empty((len(x_m), ny * nz, 3))
        points_m[:, :, 0] = x_m[:, None]
        points_m[:, :, 1:] = slab_yz_m
        signed_m = igl.signed_distance(
            points_m.reshape(-1, 3),
            exact._vertices_m,
            exact._faces,
            igl.SIGNED_DISTANCE_TYPE_WINDING_NUMBER,
        )[0]
        values_m[start : start + len(x_m)] = signed_m.reshape(len(x_m), ny, nz)
    return values_m


def _cache_key(digest: str, config: SdfConfig, bounds_m) -> str:
    bounds = (
        "mesh" if bounds_m is None else repr(check_finite("bounds_m", bounds_m, (2, 3)).tolist())
    )
    text = f"v{_CACHE_FORMAT}|{digest}|{config.voxel_m!r}|{config.padding_m!r}|{bounds}"
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _load_cached(path: Path, mesh, config, bounds_m) -> SignedDistanceField | None:
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            values_m = data["values_m"]
            stored_hash = str(data["mesh_hash"])
            stored_origin_m = data["origin_m"]
        field = SignedDistanceField._from_values(mesh, config, bounds_m, values_m)
        if stored_hash != field.mesh_hash or not np.array_equal(stored_origin_m, field.bounds_m[0]):
            return None
        if not np.all(np.isfinite(values_m)):
            return None
        return field
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None  # A corrupt or foreign file: recompute and overwrite it.


def _save_cached(path: Path, field: SignedDistanceField) -> None:
    def write(handle):
        np.savez(
            handle,
            values_m=field.values_m,
            origin_m=field.bounds_m[0],
            mesh_hash=np.array(field.mesh_hash),
        )

    try:
        atomic_write(path, write)
    except OSError as error:
        warnings.warn(f"could not cache the SDF grid in {path}: {error}", stacklevel=3)
