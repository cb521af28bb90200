"""The insertion fixture: a block on the plate with a blind hole shaped like the object.

The hole is the object's insertion cross-section grown by half the clearance on every side,
and the block stands at ``EnvironmentConfig.fixture_center_m``, away from the poke region.
World frame, lengths in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from shapely import affinity
from shapely.geometry import Polygon

from estimation.geometry.se3 import make_pose
from tacgraph_gym.sim.environment import EnvironmentConfig
from tacgraph_gym.sim.objects import ObjectModel, freeze_parts

__all__ = ["MAX_FIXTURE_PARTS", "MIN_WALL_M", "FixtureModel", "build_fixture", "hole_outline"]

#: Thinnest fixture wall around the hole, m.
MIN_WALL_M = 0.005
#: Prisms beyond this make PyBullet's compound shape slow to build and to collide.
MAX_FIXTURE_PARTS = 200
# Rounded corners of the hole outline: segments per quarter turn.
_HOLE_QUAD_SEGS = 8
# Simplification tried, in turn, on cross-sections too detailed for MAX_FIXTURE_PARTS, m.
_OUTLINE_TOLERANCES_M = (0.0, 2.5e-5, 5e-5, 1e-4, 2.5e-4)


@dataclass(frozen=True, eq=False)
class FixtureModel:
    """The insertion fixture for one object: a block with a blind hole, world frame.

    Attributes:
        mesh: Watertight surface, world frame, m.
        convex_parts: (V_i, 3) vertex arrays, world frame, m: the floor slab, then one
            triangular prism per triangle of the (footprint minus hole) region.
        hole_world: The hole outline in world xy, m.
        world_T_hole: (4, 4) pose at which the object sits centred in the hole, tip on the
            hole floor, its -z axis along world -z (a pure translation).
        floor_z_m: Height of the hole floor, m.
        top_z_m: Height of the fixture's top face, m.
    """

    mesh: trimesh.Trimesh
    convex_parts: tuple[np.ndarray, ...]
    hole_world: Polygon
    world_T_hole: np.ndarray
    floor_z_m: float
    top_z_m: float


def build_fixture(obj: ObjectModel, config: EnvironmentConfig) -> FixtureModel:
    """Builds the fixture block whose blind hole fits ``obj``'s cross-section with clearance.

    The object's frame origin maps to ``config.fixture_center_m``, so an object at
    ``world_T_hole`` is centred in the hole whatever its cross-section's shape.

    Raises:
        ValueError: If the hole leaves a wall thinner than 5 mm; the message gives the
            fixture size that would fit.
    """
    center_x_m, center_y_m = config.fixture_center_m
    floor_z_m = config.floor_thickness_m
    top_z_m = floor_z_m + config.hole_depth_m
    footprint = config.fixture_footprint()
    hole = affinity.translate(hole_outline(obj, config.clearance_m), center_x_m, center_y_m)
    if not footprint.buffer(-MIN_WALL_M, join_style="mitre").contains(hole):
        hole_x_min, hole_y_min, hole_x_max, hole_y_max = hole.bounds
        need_x_m = 2 * max(center_x_m - hole_x_min, hole_x_max - center_x_m) + 2 * MIN_WALL_M
        need_y_m = 2 * max(center_y_m - hole_y_min, hole_y_max - center_y_m) + 2 * MIN_WALL_M
        raise ValueError(
            f"the hole for {obj.name!r} does not fit in the {_mm(config.fixture_size_m)} mm "
            f"fixture with a {MIN_WALL_M * 1e3:.0f} mm wall: set fixture_size_m to at least "
            f"({need_x_m:.3f}, {need_y_m:.3f}) m"
        )

    walls = footprint.difference(hole)
    walls_mesh = trimesh.creation.extrude_polygon(walls, config.hole_depth_m)
    walls_mesh.apply_translation([0.0, 0.0, floor_z_m])
    x_min_m, y_min_m, x_max_m, y_max_m = footprint.bounds
    floor = trimesh.creation.box(bounds=[[x_min_m, y_min_m, 0.0], [x_max_m, y_max_m, floor_z_m]])
    mesh = trimesh.boolean.union([floor, walls_mesh], engine="manifold")

    corners_xy, triangles = trimesh.creation.triangulate_polygon(walls, engine="earcut")
    prisms = [floor.vertices]
    for triangle in triangles:
        xy = corners_xy[triangle]
        prisms.append(
            np.vstack([np.column_stack([xy, np.full(3, z_m)]) for z_m in (floor_z_m, top_z_m)])
        )
    world_T_hole = make_pose(translation_m=[center_x_m, center_y_m, floor_z_m - obj.tip_z_m])
    world_T_hole.flags.writeable = False
    return FixtureModel(
        mesh=mesh,
        convex_parts=freeze_parts(prisms),
        hole_world=hole,
        world_T_hole=world_T_hole,
        floor_z_m=floor_z_m,
        top_z_m=top_z_m,
    )


def hole_outline(obj: ObjectModel, clearance_m: float) -> Polygon:
    """The hole in the object's xy frame, m: the cross-section grown by clearance_m / 2.

    A detailed custom cross-section is first simplified, by at most 0.25 mm (which eats into
    the clearance by as much), until the walls triangulate into fewer than
    MAX_FIXTURE_PARTS prisms (one per hole vertex, plus five).

    Raises:
        ValueError: If even the coarsest simplification leaves too many vertices.
    """
    for tolerance_m in _OUTLINE_TOLERANCES_M:
        section = obj.cross_section.simplify(tolerance_m) if tolerance_m else obj.cross_section
        hole = section.buffer(clearance_m / 2, join_style="round", quad_segs=_HOLE_QUAD_SEGS)
        if len(hole.exterior.coords) - 1 + 5 < MAX_FIXTURE_PARTS:
            return hole
    raise ValueError(
        f"the cross-section of {obj.name!r} has too detailed an outline "
        f"({len(obj.cross_section.exterior.coords) - 1} vertices) for a fixture of fewer than "
        f"{MAX_FIXTURE_PARTS} convex parts; simplify the mesh"
    )


def _mm(lengths_m: tuple[float, ...]) -> str:
    return " x ".join(f"{length * 1e3:.0f}" for length in lengths_m)
