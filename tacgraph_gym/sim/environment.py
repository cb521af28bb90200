"""The known environment the object is poked against, and where everything stands on it.

World frame: +z up, the plate's top surface is z = 0. The built-in environment is a plate
centred on the origin with a raised step on it whose -x face is a wall at x = 0; pokes aim at
the plate just in front of the wall, the wall's edge and the step's top. The insertion
fixture (:mod:`tacgraph_gym.sim.fixture`) is a separate block standing on the plate at
``fixture_center_m``; :class:`EnvironmentConfig` places it and checks that it overlaps
neither the step nor the poke region. Lengths are metres.

Default layout (mm), seen from above::

    plate   x in [-150, 150], y in [-120, 120], z in [-10, 0]
    step    x in [0, 60],     y in [-60, 60],   z in [0, 15]
    fixture x in [-125, -55], y in [-35, 35],   z in [0, 30]; hole floor at z = 5
    pokes   x in [-30, 30],   y in [-40, 40]
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import trimesh
from shapely.geometry import Polygon, box

from estimation.config_checks import check_fields
from estimation.validate import check_finite
from tacgraph_gym.sim.objects import freeze_parts, load_mesh_file

__all__ = ["EnvironmentConfig", "EnvironmentModel", "build_environment", "load_environment"]

# A custom environment larger than this in any direction is taken to be in millimetres.
_MAX_ENVIRONMENT_EXTENT_M = 3.0
# Pokes on a custom environment stay this fraction of its size away from each xy edge.
_POKE_INSET_FRACTION = 0.1


@dataclass(frozen=True)
class EnvironmentConfig:
    """Where the plate, step and insertion fixture are. Lengths in m, world frame.

    Attributes:
        plate_size_m: Plate (x, y, thickness), centred on the origin, top face at z = 0.
        step_size_m: Raised block (x, y, height) on the plate spanning x in [0, x] and
            y in [-y/2, y/2]; its -x face is the wall at x = 0.
        fixture_center_m: Hole centre (x, y) on the plate; also the fixture block's centre.
        fixture_size_m: Fixture block footprint (x, y).
        clearance_m: Total clearance: the hole is the cross-section offset outward by
            clearance_m / 2 on every side.
        hole_depth_m: Depth of the blind hole.
        floor_thickness_m: Fixture material under the hole; the fixture top is at
            z = floor_thickness_m + hole_depth_m.
    """

    plate_size_m: tuple[float, float, float] = (0.30, 0.24, 0.01)
    step_size_m: tuple[float, float, float] = (0.06, 0.12, 0.015)
    fixture_center_m: tuple[float, float] = (-0.09, 0.0)
    fixture_size_m: tuple[float, float] = (0.07, 0.07)
    clearance_m: float = 0.003
    hole_depth_m: float = 0.025
    floor_thickness_m: float = 0.005

    def __post_init__(self):
        check_fields(self)  # every field's type (estimation.config_checks)
        for name, shape in (
            ("plate_size_m", (3,)),
            ("step_size_m", (3,)),
            ("fixture_size_m", (2,)),
            ("hole_depth_m", ()),
            ("floor_thickness_m", ()),
        ):
            if np.any(check_finite(name, getattr(self, name), shape) <= 0.0):
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        check_finite("fixture_center_m", self.fixture_center_m, (2,))
        if check_finite("clearance_m", self.clearance_m, ()) < 0.0:
            raise ValueError(f"clearance_m must be >= 0, got {self.clearance_m}")
        plate = self.plate_footprint()
        for name, footprint in (
            ("step", self.step_footprint()),
            ("fixture", self.fixture_footprint()),
        ):
            if not plate.contains(footprint):
                raise ValueError(f"the {name} {footprint.bounds} m must lie on the plate")
        (poke_x_min_m, poke_x_max_m), (poke_y_min_m, poke_y_max_m) = self.poke_region_m()
        poke = box(poke_x_min_m, poke_y_min_m, poke_x_max_m, poke_y_max_m)
        if self.fixture_footprint().intersects(self.step_footprint().union(poke)):
            raise ValueError(
                f"the fixture footprint {self.fixture_footprint().bounds} m overlaps the step "
                f"or the poke region {poke.bounds} m; move fixture_center_m"
            )

    def plate_footprint(self) -> Polygon:
        """The plate's outline in world xy, m."""
        size_x_m, size_y_m, _ = self.plate_size_m
        return box(-size_x_m / 2, -size_y_m / 2, size_x_m / 2, size_y_m / 2)

    def step_footprint(self) -> Polygon:
        """The step's outline in world xy, m."""
        size_x_m, size_y_m, _ = self.step_size_m
        return box(0.0, -size_y_m / 2, size_x_m, size_y_m / 2)

    def fixture_footprint(self) -> Polygon:
        """The fixture block's outline in world xy, m."""
        (center_x_m, center_y_m), (size_x_m, size_y_m) = self.fixture_center_m, self.fixture_size_m
        return box(
            center_x_m - size_x_m / 2,
            center_y_m - size_y_m / 2,
            center_x_m + size_x_m / 2,
            center_y_m + size_y_m / 2,
        )

    def poke_region_m(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """Where pokes aim: ((x_min, x_max), (y_min, y_max)), m, world frame.

        Half a step length either side of the wall, over the middle two thirds of the step's
        width.
        """
        size_x_m, size_y_m, _ = self.step_size_m
        return ((-size_x_m / 2, size_x_m / 2), (-size_y_m / 3, size_y_m / 3))


@dataclass(frozen=True, eq=False)
class EnvironmentModel:
    """The static environment that the object is poked against (not the fixture).

    Attributes:
        mesh: Watertight surface, world frame, m.
        convex_parts: (V_i, 3) vertex arrays, world frame, m, of convex pieces whose union is
            the mesh; empty for a custom mesh, meaning "use the mesh as a static concave
            triangle mesh".
        poke_region_m: ((x_min, x_max), (y_min, y_max)), world frame, m, that pokes aim at.
        source: ``"builtin"`` or the resolved file path.
    """

    mesh: trimesh.Trimesh
    convex_parts: tuple[np.ndarray, ...]
    poke_region_m: tuple[tuple[float, float], tuple[float, float]]
    source: str


def build_environment(config: EnvironmentConfig = EnvironmentConfig()) -> EnvironmentModel:
    """Builds the plate-and-step environment described by ``config``."""
    plate_x_m, plate_y_m, plate_thickness_m = config.plate_size_m
    step_x_m, step_y_m, step_height_m = config.step_size_m
    plate = trimesh.creation.box(
        bounds=[
            [-plate_x_m / 2, -plate_y_m / 2, -plate_thickness_m],
            [plate_x_m / 2, plate_y_m / 2, 0],
        ]
    )
    step = trimesh.creation.box(
        bounds=[[0.0, -step_y_m / 2, 0.0], [step_x_m, step_y_m / 2, step_height_m]]
    )
    mesh = trimesh.boolean.union([plate, step], engine="manifold")
    return EnvironmentModel(
        mesh=mesh,
        convex_parts=freeze_parts([plate.vertices, step.vertices]),
        poke_region_m=config.poke_region_m(),
        source="builtin",
    )


def load_environment(
    path: str | os.PathLike, config: EnvironmentConfig = EnvironmentConfig()
) -> EnvironmentModel:
    """Loads a custom static environment from a watertight mesh file (world frame, m).

    The poke region is the mesh's xy bounding box seen from above, inset by 10 % of its size
    on each side. ``config`` is used to check that the fixture footprint lies within it.

    Raises:
        FileNotFoundError: If the file does not exist.
        ValueError: If the file is not a usable mesh (see
            :func:`tacgraph_gym.sim.objects.load_mesh_file`; anything over 3 m is taken to be in
            millimetres), or if the fixture footprint falls outside the mesh's xy extent.
    """
    mesh = load_mesh_file(path, max_extent_m=_MAX_ENVIRONMENT_EXTENT_M)
    (x_min_m, y_min_m, _), (x_max_m, y_max_m, _) = mesh.bounds
    inset_x_m = _POKE_INSET_FRACTION * (x_max_m - x_min_m)
    inset_y_m = _POKE_INSET_FRACTION * (y_max_m - y_min_m)
    if not box(x_min_m, y_min_m, x_max_m, y_max_m).contains(config.fixture_footprint()):
        raise ValueError(
            f"the fixture footprint {config.fixture_footprint().bounds} m lies outside the "
            f"environment {path} (xy bounds {(x_min_m, y_min_m, x_max_m, y_max_m)} m); "
            "move EnvironmentConfig.fixture_center_m"
        )
    return EnvironmentModel(
        mesh=mesh,
        convex_parts=(),
        poke_region_m=(
            (float(x_min_m + inset_x_m), float(x_max_m - inset_x_m)),
            (float(y_min_m + inset_y_m), float(y_max_m - inset_y_m)),
        ),
        source=str(os.path.realpath(path)),
    )
