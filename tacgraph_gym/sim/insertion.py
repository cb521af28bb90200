"""The paper's open-loop insertion protocol: where the gripper starts, and what counts as in.

The gripper puts the *estimated* object over the fixture's hole, axis vertical, and descends
until the estimated tip is just above the hole floor or the fixture pushes back too hard.
:meth:`tacgraph_gym.sim.world.TactileWorld.insert` runs the motion (the physics lives there);
this module holds the protocol's start pose and its verdict, which depend on geometry only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon

from estimation.config_checks import check_fields
from estimation.geometry.se3 import invert_pose
from tacgraph_gym.sim.fixture import FixtureModel

__all__ = ["InsertionConfig", "InsertionResult", "inside_hole", "insertion_result", "start_pose"]

#: Points this close outside the hole's outline still count as inside it, m.
_HOLE_TOLERANCE_M = 2e-4


@dataclass(frozen=True)
class InsertionConfig:
    """The paper's open-loop insertion protocol. SI units.

    The gripper puts the estimated object over the hole, axis vertical, ``start_height_m``
    above the fixture, and descends at ``speed_m_s`` until the estimated tip is
    ``release_height_m`` above the hole floor, or the fixture feels more than
    ``force_limit_n``. Success: the force limit was never passed, and the true tip is inside
    the hole within ``depth_tolerance_m`` of the release depth.

    Attributes:
        start_height_m: Height of the estimated tip above the fixture's top at the start.
        speed_m_s: Descent speed.
        force_limit_n: The descent stops when the fixture's force on the object exceeds this.
        release_height_m: Height of the estimated tip above the hole floor where it stops.
        depth_tolerance_m: How far short of the release depth the true tip may stop.
        standoff_m: The descent through free space is skipped up to this far short of the
            object's first touch of the fixture (all of it when there is none): what the
            descent would reach there, without its simulation steps. Infinite: no skip (the
            full descent).
    """

    start_height_m: float = 0.008
    speed_m_s: float = 0.04
    force_limit_n: float = 5.0
    release_height_m: float = 0.005
    depth_tolerance_m: float = 0.002
    standoff_m: float = 0.002

    def __post_init__(self) -> None:
        check_fields(
            self,
            positive=("start_height_m", "speed_m_s", "force_limit_n", "depth_tolerance_m"),
            non_negative=("release_height_m", "standoff_m"),
            unbounded=("standoff_m",),
        )


@dataclass(frozen=True)
class InsertionResult:
    """Outcome of one open-loop insertion.

    Attributes:
        success: The object went in (see :class:`InsertionConfig`).
        max_force_n: Largest force the fixture felt.
        depth_m: How far the object's true tip went below the fixture's top surface.
    """

    success: bool
    max_force_n: float
    depth_m: float


def start_pose(
    fixture: FixtureModel, gripper_T_object_rest: np.ndarray, config: InsertionConfig
) -> tuple[np.ndarray, float]:
    """Where the gripper starts: the estimated object centred over the hole, axis vertical.

    Args:
        fixture: The fixture holding the hole.
        gripper_T_object_rest: (4, 4) estimated rest pose o_r.
        config: The protocol.

    Returns:
        The (4, 4) world_T_gripper that holds the estimated object's tip
        ``config.start_height_m`` above the fixture's top, and that tip's height above the
        hole floor, m.
    """
    world_T_object_start = fixture.world_T_hole.copy()
    rise = fixture.top_z_m - fixture.floor_z_m + config.start_height_m
    world_T_object_start[2, 3] += rise
    return world_T_object_start @ invert_pose(gripper_T_object_rest), rise


def insertion_result(
    world_p_vertices: np.ndarray, max_force_n: float, fixture: FixtureModel, config: InsertionConfig
) -> InsertionResult:
    """The verdict on an insertion from where the object ended up.

    Args:
        world_p_vertices: (N, 3) m, the object's mesh vertices at the end, world frame.
        max_force_n: Largest force the fixture felt during the descent.
        fixture: The fixture holding the hole.
        config: The protocol.
    """
    tip_z = world_p_vertices[:, 2].min()
    depth = fixture.top_z_m - tip_z
    below_top = world_p_vertices[world_p_vertices[:, 2] < fixture.top_z_m]
    inside = inside_hole(below_top, fixture.hole_world)
    required = (
        fixture.top_z_m - fixture.floor_z_m - config.release_height_m - config.depth_tolerance_m
    )
    success = max_force_n <= config.force_limit_n and inside and depth >= required
    return InsertionResult(bool(success), float(max_force_n), float(depth))


def inside_hole(world_p_points: np.ndarray, hole: Polygon) -> bool:
    """True if every (N, 3) point's (x, y) lies inside the hole outline (0.2 mm tolerance).

    An empty set of points is not inside: the object never reached the hole.
    """
    if len(world_p_points) == 0:
        return False
    inside = shapely.contains_xy(
        hole.buffer(_HOLE_TOLERANCE_M), world_p_points[:, 0], world_p_points[:, 1]
    )
    return bool(np.all(inside))
