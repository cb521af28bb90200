"""The grasped objects: the six paper objects built in code, and custom meshes from files.

Every object lives in its own *object frame*; lengths are metres. The insertion axis is the
object's -z axis. For the built-in objects the origin is at the centre of the bottom (tip) end:
the tip is at z = 0, the object extends along +z, and the centroid of the insertion
cross-section is at x = y = 0. Each built-in is a union of convex primitives, so its convex
decomposition for PyBullet is exact. Sizes suit a parallel-jaw gripper with two GelSight Mini
pads (18 x 24 mm, opening up to 70 mm) and a 25 mm deep hole: every object is at least 60 mm
long so the grasp sits well above the part that enters the hole.

=====================  ===================================================  ======  =====  =====
name                   shape (mm)                                           section volume parts
                                                                            (mm^2)  (cm^3)
=====================  ===================================================  ======  =====  =====
``cylinder``           diameter 25, length 75 (64 sections)                 490.1   36.76  1
``rectangle``          box 30 (x) x 20 (y) x 75 (z)                         600.0   45.00  1
``quarter_cylinder``   quarter disc of radius 32 (flat faces along +x, +y   803.7   60.28  1
                       from its corner, 24 arc segments) extruded 75; the
                       disc is shifted so its centroid is on the z axis
``slanted_rectangle``  30 (x) x 20 (y) prism, 75 long at x = -15 and 60     600.0   40.50  1
                       long at x = +15: the bottom is cut on a slant that
                       rises 15 mm from the tip (z = 0) to the +x edge
``wrench``             6 thick (y). Handle 14 wide (x), z in [0, 95]; open- 84.0    10.92  4
                       end head of diameter 34 centred at z = 100 with a
                       13 wide, 20 deep jaw opening towards +z (cheek tips
                       at z = 115.7). Parts: handle and three head prisms
``screwdriver``        flat blade 7 (x) x 1.5 (y), z in [0, 8]; shaft       38.4    30.97  3
                       diameter 7, z in [7.5, 53.5]; handle diameter 26,
                       z in [53, 108]
=====================  ===================================================  ======  =====  =====

"section" is the cross-section area for the default 25 mm insertion depth. The smallest
grasp widths are 25, 20, 32, 20, 6 and 26 mm, all within the 70 mm opening.

The procedural pegs of :mod:`tacgraph_gym.sim.procedural` (``procedural-train-000`` …,
``procedural-test-000`` …) load by name too, are built in code the same way (exact convex
parts, tip at z = 0, centred) and are cached like the built-ins; :data:`OBJECT_NAMES` stays the
six paper objects.

Custom objects are loaded from STL/OBJ/PLY files (in metres, watertight) and keep the file's
own frame: the insertion axis is still object -z, :attr:`ObjectModel.tip_z_m` says where the
tip is, and their convex parts come from PyBullet's V-HACD (cached on disk by mesh hash under
``$TACGRAPH_CACHE/vhacd`` or ``~/.cache/tacgraph_gym/vhacd``).

Built-in and procedural models are cached per (name, insertion depth) and shared between
callers: treat an :class:`ObjectModel` and its mesh as read-only (never call an in-place trimesh
method on it; ``obj.mesh.copy()`` first).
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import os
import sys
import tempfile
import warnings
import zipfile
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
import trimesh
from scipy.spatial import ConvexHull
from shapely import affinity
from shapely.geometry import MultiPolygon, Polygon, box

from estimation.cache import atomic_write, cache_dir
from estimation.geometry.sdf import mesh_hash
from estimation.validate import check_positive
from tacgraph_gym.sim import procedural

__all__ = [
    "INSERTION_OBJECTS",
    "OBJECT_NAMES",
    "TEST_OBJECTS",
    "TRAIN_OBJECTS",
    "ObjectModel",
    "cross_section_of",
    "freeze_parts",
    "load_mesh_file",
    "load_object",
    "min_grasp_width_m",
]

OBJECT_NAMES = (
    "cylinder",
    "rectangle",
    "quarter_cylinder",
    "slanted_rectangle",
    "wrench",
    "screwdriver",
)
TRAIN_OBJECTS = ("cylinder", "rectangle", "quarter_cylinder")
TEST_OBJECTS = ("slanted_rectangle", "wrench", "screwdriver")
INSERTION_OBJECTS = ("cylinder", "rectangle", "quarter_cylinder", "wrench")

_MIN_EXTENT_M = 1e-3
_MIN_VOLUME_M3 = 1e-9
# V-HACD voxel budget: 1e5 voxels resolve features of a few percent of the object size,
# enough for contact, in a fraction of the time PyBullet's own default (1e6) takes.
_VHACD_RESOLUTION = 100_000
# Slivers between projected triangles are merged by growing and shrinking the union by this.
_SLIVER_M = 1e-6


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """A rigid object that the gripper holds and inserts along its -z axis.

    Attributes:
        name: The built-in or procedural name, or the file's stem for a custom mesh.
        mesh: Watertight surface, object frame, m. Shared; do not mutate.
        convex_parts: (V_i, 3) vertex arrays, object frame, m, of convex pieces whose union
            is the mesh (exact for built-in and procedural objects, V-HACD approximation for
            custom meshes).
        cross_section: The xy silhouette, object frame, m, of the part of the mesh with
            z <= tip_z_m + insertion_depth_m; a simple polygon (holes filled).
        insertion_depth_m: How much of the bottom enters the hole, m.
        source: ``"builtin"``, ``"procedural"`` or the resolved file path.
    """

    name: str
    mesh: trimesh.Trimesh
    convex_parts: tuple[np.ndarray, ...]
    cross_section: Polygon
    insertion_depth_m: float
    source: str

    @property
    def tip_z_m(self) -> float:
        """The lowest z of the mesh, object frame, m (0 for built-in and procedural objects)."""
        return float(self.mesh.bounds[0, 2])

    @functools.cached_property
    def mesh_hash(self) -> str:
        """A stable hex digest of the mesh's vertices and faces, for on-disk caches."""
        return mesh_hash(self.mesh)


def load_object(
    spec: str | os.PathLike,
    *,
    max_width_m: float = 0.07,
    insertion_depth_m: float = 0.025,
) -> ObjectModel:
    """Loads a built-in or procedural object by name, or a custom watertight mesh from a file.

    Args:
        spec: One of :data:`OBJECT_NAMES`, a procedural peg's name
            (:func:`tacgraph_gym.sim.procedural.peg_names`), or a path to an STL/OBJ/PLY file
            in metres.
        max_width_m: The gripper's largest opening, m; the object must be graspable with it.
        insertion_depth_m: How much of the bottom enters the hole, m; sets the cross-section.

    Returns:
        The object model, in its object frame.

    Raises:
        FileNotFoundError: If ``spec`` looks like a path and no such file exists.
        ValueError: If ``spec`` is neither a built-in or procedural name nor a path (a name
            ``procedural-…`` outside the sets included), if the file is not a
            usable mesh (not a mesh, empty, not watertight, degenerate, in millimetres), or if
            the object is wider than ``max_width_m`` in every closing direction.
    """
    max_width_m = check_positive("max_width_m", max_width_m)
    insertion_depth_m = check_positive("insertion_depth_m", insertion_depth_m)
    if isinstance(spec, str) and (spec in OBJECT_NAMES or procedural.is_peg_name(spec)):
        model = _builtin_object(spec, insertion_depth_m)
        _check_graspable(model.mesh, f"object {spec!r}", max_width_m)
        return model
    path = _object_path(spec)
    mesh = load_mesh_file(path)
    # Everything is validated before the (possibly slow, cached) decomposition runs.
    _check_graspable(mesh, str(path), max_width_m)
    cross_section = cross_section_of(mesh, insertion_depth_m)
    parts = (mesh.vertices,) if mesh.is_convex else _cached_vhacd_parts(mesh)
    return ObjectModel(
        name=path.stem,
        mesh=mesh,
        convex_parts=freeze_parts(parts),
        cross_section=cross_section,
        insertion_depth_m=insertion_depth_m,
        source=str(path.resolve()),
    )


def min_grasp_width_m(mesh: trimesh.Trimesh) -> float:
    """The smallest width of ``mesh``, m, over closing directions in the object xy plane.

    The jaws close perpendicular to the object's z axis; the width along a unit direction
    ``d`` is ``max(d . v) - min(d . v)`` over the vertices ``v``. Rather than sampling
    directions, this evaluates the exact minimum: by the rotating-calipers argument it is
    attained normal to an edge of the 2D convex hull of the xy-projected vertices.
    """
    xy = np.asarray(mesh.vertices)[:, :2]
    hull_xy = xy[ConvexHull(xy).vertices]
    edges = np.roll(hull_xy, -1, axis=0) - hull_xy
    normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    projections = hull_xy @ normals.T
    return float((projections.max(axis=0) - projections.min(axis=0)).min())


def load_mesh_file(path: str | os.PathLike, *, max_extent_m: float = 1.0) -> trimesh.Trimesh:
    """Reads a watertight triangle mesh in metres from an STL/OBJ/PLY (or any trimesh) file.

    Scenes are concatenated into one mesh; inverted winding is fixed so the volume is positive.

    Args:
        path: The file.
        max_extent_m: A bounding-box extent above this means the file is in millimetres.

    Raises:
        FileNotFoundError: If the file does not exist.
        ValueError: Naming the file, if it is not a mesh, has no faces, looks like
            millimetres, is degenerate (extent < 1 mm or volume <= 1e-9 m^3) or is not
            watertight.
    """
    path = Path(path).expanduser()
    if not path.exists():
        raise FileNotFoundError(f"mesh file not found: {path}")
    if not path.is_file():
        raise ValueError(f"{path} is not a file")
    try:
        loaded = trimesh.load(path)
    except Exception as error:  # trimesh raises many types for unreadable files
        raise ValueError(
            f"{path} could not be read as a mesh (expected STL/OBJ/PLY): {error}"
        ) from error
    mesh: trimesh.Geometry = loaded
    if isinstance(loaded, trimesh.Scene):
        geometries = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        mesh = trimesh.util.concatenate(geometries) if geometries else trimesh.Trimesh()
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"{path} is a {type(loaded).__name__}, not a triangle mesh")
    if len(mesh.faces) == 0:
        raise ValueError(f"{path} contains no faces (empty, a point cloud, or not a mesh file)")
    _check_finite_vertices(path, mesh)
    pieces = mesh.split(only_watertight=False)
    if len(pieces) > 1:
        raise ValueError(
            f"{path} is {len(pieces)} separate pieces; an object must be one connected solid "
            "(join them, or keep the one you mean)"
        )
    extents_m = mesh.extents
    if extents_m.max() > max_extent_m:
        raise ValueError(
            f"{path} looks like it is in millimetres (bounding box {_mm_text(extents_m, 1.0)}"
            f" units > {max_extent_m} m): meshes must be in metres, scale it by 0.001"
        )
    if extents_m.min() < _MIN_EXTENT_M:
        raise ValueError(
            f"{path} is degenerate: its bounding box {_mm_text(extents_m)} mm is thinner "
            f"than {_MIN_EXTENT_M * 1e3:.0f} mm"
        )
    if not mesh.is_watertight:
        raise ValueError(
            f"{path} is not watertight (it has holes or non-manifold edges); close it first, "
            "e.g. with trimesh.repair.fill_holes(mesh) or a mesh tool such as MeshLab/Blender"
        )
    if mesh.volume < 0.0:
        mesh.invert()
    if mesh.volume <= _MIN_VOLUME_M3:
        raise ValueError(
            f"{path} is degenerate: its volume {mesh.volume:.3g} m^3 is <= {_MIN_VOLUME_M3:g} m^3"
        )
    return mesh


def _check_finite_vertices(path: Path, mesh: trimesh.Trimesh) -> None:
    """Raises ValueError if the file has NaN or inf vertices (loading drops their faces)."""
    raw = trimesh.load(path, process=False)
    vertices = [np.asarray(mesh.vertices)]
    if isinstance(raw, trimesh.Trimesh):
        vertices.append(np.asarray(raw.vertices))
    bad = max(int((~np.isfinite(v)).any(axis=1).sum()) for v in vertices)
    if bad:
        raise ValueError(f"{path} has {bad} vertices with NaN or inf coordinates; fix the file")


def cross_section_of(mesh: trimesh.Trimesh, insertion_depth_m: float) -> Polygon:
    """The xy silhouette, m, of the part of ``mesh`` with z <= tip_z + insertion_depth_m.

    Every vertical line through the silhouette first meets the solid on a face below the cut,
    so the silhouette is the union of the xy projections of the faces kept by the cut.
    Interior holes are filled and only the largest piece is kept.
    """
    cut_z_m = float(mesh.bounds[0, 2]) + insertion_depth_m
    bottom = mesh
    if cut_z_m < mesh.bounds[1, 2]:
        bottom = mesh.slice_plane(plane_origin=[0.0, 0.0, cut_z_m], plane_normal=[0.0, 0.0, -1.0])
    triangles = bottom.triangles[:, :, :2]
    edge_a, edge_b = triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    area2 = np.abs(edge_a[:, 0] * edge_b[:, 1] - edge_a[:, 1] * edge_b[:, 0])
    triangles = triangles[area2 > 1e-14]  # drop vertical faces, which project to lines
    union = shapely.union_all(shapely.polygons(triangles))
    union = union.buffer(_SLIVER_M, join_style="mitre").buffer(-_SLIVER_M, join_style="mitre")
    pieces = list(union.geoms) if isinstance(union, MultiPolygon) else [union]
    largest = max(pieces, key=lambda piece: piece.area)
    return Polygon(largest.exterior).simplify(1e-7)


def _object_path(spec: str | os.PathLike) -> Path:
    """Turns a non-built-in ``spec`` into a path, or says what names would have worked."""
    text = os.fspath(spec)
    path = Path(text).expanduser()
    looks_like_path = (
        not isinstance(spec, str) or os.sep in text or "/" in text or path.suffix != ""
    )
    if not path.exists() and not looks_like_path:
        if text.startswith("procedural-"):
            procedural.parse_peg_name(text)  # not a peg of the sets: it says which are
        raise ValueError(
            f"unknown object {text!r}: use one of {', '.join(OBJECT_NAMES)}, a procedural "
            "peg (procedural-train-NNN, procedural-test-NNN), or a path to an STL/OBJ/PLY "
            "mesh file in metres"
        )
    return path


def _check_graspable(mesh: trimesh.Trimesh, what: str, max_width_m: float) -> None:
    width_m = min_grasp_width_m(mesh)
    if width_m > max_width_m:
        raise ValueError(
            f"{what} is too wide to grasp: its smallest width across object z is "
            f"{width_m * 1e3:.1f} mm > max_width_m = {max_width_m * 1e3:.1f} mm"
        )


# ---------------------------------------------------------------- V-HACD and its disk cache


def _cached_vhacd_parts(mesh: trimesh.Trimesh) -> tuple[np.ndarray, ...]:
    """Convex parts of a concave mesh from V-HACD, read from or written to the disk cache."""
    cache_path = cache_dir("vhacd") / f"{mesh_hash(mesh)}.npz"
    if cache_path.exists():
        try:
            with np.load(cache_path) as data:
                parts = tuple(data[f"arr_{i}"] for i in range(len(data.files)))
            if parts and all(p.ndim == 2 and p.shape[1] == 3 and len(p) >= 4 for p in parts):
                return parts
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            pass  # A corrupt or foreign file: recompute and overwrite it below.
    parts = _vhacd_parts(mesh)
    try:
        atomic_write(cache_path, lambda handle: np.savez(handle, *parts))
    except OSError as error:
        warnings.warn(f"could not cache V-HACD parts in {cache_path}: {error}", stacklevel=3)
    return parts


def _vhacd_parts(mesh: trimesh.Trimesh) -> tuple[np.ndarray, ...]:
    """Runs PyBullet's V-HACD; returns the (V_i, 3) hull vertices of each convex part."""
    with tempfile.TemporaryDirectory(prefix="tacgraph_vhacd_") as work_dir:
        in_path = os.path.join(work_dir, "in.obj")
        out_path = os.path.join(work_dir, "out.obj")
        mesh.export(in_path, file_type="obj")
        # PyBullet prints its build time on import, and V-HACD its usage and progress, in C++.
        with _stdout_silenced():
            import pybullet

            pybullet.vhacd(
                in_path,
                out_path,
                os.path.join(work_dir, "log.txt"),
                resolution=_VHACD_RESOLUTION,
            )
        if not os.path.exists(out_path):
            raise RuntimeError("pybullet.vhacd wrote no output for the mesh")
        result = trimesh.load(out_path, force="mesh", process=False)
    if not isinstance(result, trimesh.Trimesh):
        raise RuntimeError("pybullet.vhacd wrote no triangle mesh for the mesh")
    bodies = result.split(only_watertight=False)
    parts = tuple(np.array(body.convex_hull.vertices) for body in bodies if len(body.vertices) >= 4)
    if not parts:
        raise RuntimeError("pybullet.vhacd returned no convex parts for the mesh")
    return parts


@contextlib.contextmanager
def _stdout_silenced() -> Iterator[None]:
    """Points the process's file descriptor 1 at /dev/null (C-level prints included)."""
    sys.stdout.flush()
    saved_fd = os.dup(1)
    null_fd = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null_fd, 1)
        yield
    finally:
        _flush_c_stdout()  # else C's buffered output would reach the restored stdout later
        os.dup2(saved_fd, 1)
        os.close(saved_fd)
        os.close(null_fd)


def _flush_c_stdout() -> None:
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):
        pass  # No C library to flush (not a POSIX system): at worst some text gets through.


# ---------------------------------------------------------------- built-in objects


@functools.cache
def _builtin_object(name: str, insertion_depth_m: float) -> ObjectModel:
    """A built-in or procedural object, built once per (name, depth) from its convex parts."""
    if name in _BUILDERS:
        parts, source = _BUILDERS[name](), "builtin"
    else:
        parts, source = procedural.build_peg(*procedural.parse_peg_name(name)), "procedural"
    mesh = parts[0] if len(parts) == 1 else trimesh.boolean.union(parts, engine="manifold")
    return ObjectModel(
        name=name,
        mesh=mesh,
        convex_parts=freeze_parts(tuple(np.array(part.vertices) for part in parts)),
        cross_section=cross_section_of(mesh, insertion_depth_m),
        insertion_depth_m=insertion_depth_m,
        source=source,
    )


def _z_cylinder(radius_m: float, z_min_m: float, z_max_m: float, sections: int) -> trimesh.Trimesh:
    cylinder = trimesh.creation.cylinder(
        radius=radius_m, height=z_max_m - z_min_m, sections=sections
    )
    cylinder.apply_translation([0.0, 0.0, (z_min_m + z_max_m) / 2])
    return cylinder


def _z_box(size_x_m: float, size_y_m: float, z_min_m: float, z_max_m: float) -> trimesh.Trimesh:
    return trimesh.creation.box(
        bounds=[[-size_x_m / 2, -size_y_m / 2, z_min_m], [size_x_m / 2, size_y_m / 2, z_max_m]]
    )


def _xz_prism(outline_xz: Polygon, thickness_y_m: float) -> trimesh.Trimesh:
    """Extrudes an outline drawn in the object xz plane by ``thickness_y_m`` centred on y = 0."""
    prism = trimesh.creation.extrude_polygon(outline_xz, thickness_y_m, mid_plane=True)
    # Rotate +90 deg about x: (u, v, w) -> (u, -w, v), so the outline's v becomes object z.
    prism.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1.0, 0.0, 0.0]))
    return prism


def _cylinder() -> list[trimesh.Trimesh]:
    return [_z_cylinder(0.0125, 0.0, 0.075, sections=64)]


def _rectangle() -> list[trimesh.Trimesh]:
    return [_z_box(0.030, 0.020, 0.0, 0.075)]


def _quarter_cylinder() -> list[trimesh.Trimesh]:
    radius_m = 0.032
    angles_rad = np.linspace(0.0, np.pi / 2, 25)
    outline = Polygon(
        [
            (0.0, 0.0),
            *zip(radius_m * np.cos(angles_rad), radius_m * np.sin(angles_rad), strict=True),
        ]
    )
    centroid = outline.centroid
    outline = affinity.translate(outline, -centroid.x, -centroid.y)
    return [trimesh.creation.extrude_polygon(outline, 0.075)]


def _slanted_rectangle() -> list[trimesh.Trimesh]:
    half_x_m, half_y_m, top_z_m = 0.015, 0.010, 0.075
    bottom_z_m = {-half_x_m: 0.0, half_x_m: 0.015}  # 75 mm long at -x, 60 mm long at +x
    corners = [
        (x, y, z)
        for x in (-half_x_m, half_x_m)
        for y in (-half_y_m, half_y_m)
        for z in (bottom_z_m[x], top_z_m)
    ]
    return [trimesh.convex.convex_hull(np.array(corners))]


def _wrench() -> list[trimesh.Trimesh]:
    thickness_m, head_radius_m, head_z_m = 0.006, 0.017, 0.100
    jaw_half_m, jaw_bottom_z_m = 0.0065, 0.097
    handle = _xz_prism(box(-0.007, 0.0, 0.007, 0.095), thickness_m)
    disc = shapely.Point(0.0, head_z_m).buffer(head_radius_m, quad_segs=12)
    big = 1.0
    # Disc minus the jaw slot, as three overlapping convex pieces: the two cheeks beside the
    # slot and the part below it.
    pieces = [
        disc.intersection(box(-big, -big, -jaw_half_m, big)),
        disc.intersection(box(jaw_half_m, -big, big, big)),
        disc.intersection(box(-big, -big, big, jaw_bottom_z_m)),
    ]
    return [handle, *(_xz_prism(piece, thickness_m) for piece in pieces)]


def _screwdriver() -> list[trimesh.Trimesh]:
    # Neighbouring parts overlap by 0.5 mm so the boolean union never meets coplanar faces.
    blade = _z_box(0.007, 0.0015, 0.0, 0.008)
    shaft = _z_cylinder(0.0035, 0.0075, 0.0535, sections=32)
    handle = _z_cylinder(0.013, 0.053, 0.108, sections=64)
    return [blade, shaft, handle]


_BUILDERS: dict[str, Callable[[], list[trimesh.Trimesh]]] = {
    "cylinder": _cylinder,
    "rectangle": _rectangle,
    "quarter_cylinder": _quarter_cylinder,
    "slanted_rectangle": _slanted_rectangle,
    "wrench": _wrench,
    "screwdriver": _screwdriver,
}


# ---------------------------------------------------------------- small helpers


def freeze_parts(parts: Iterable[np.ndarray]) -> tuple[np.ndarray, ...]:
    """Read-only float copies of (V_i, 3) vertex arrays, safe to share between models."""
    frozen = []
    for part in parts:
        part = np.array(part, dtype=float)
        part.flags.writeable = False
        frozen.append(part)
    return tuple(frozen)


def _mm_text(extents_m: np.ndarray, scale: float = 1e3) -> str:
    return " x ".join(f"{extent * scale:.3g}" for extent in extents_m)
