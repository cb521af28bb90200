"""Pokes: short guarded moves of the held object into the known environment.

A poke tilts the gripper away from vertical by ``tilt_rad`` toward the azimuth
``azimuth_rad`` (world xy-plane, from +x toward +y) and moves it along its own approach axis
(gripper +z) so that the object's leading point heads for ``target_xy_m`` on the environment.
It stops when the grasp force reaches ``force_threshold_n`` or after ``travel_limit_m``.

:func:`free_travel` predicts, from the meshes alone, how far a held object moves along a
poke before it first touches the environment, and where: :meth:`TactileWorld.poke` uses it
to skip the free-space part of the approach, and the ``info-gain`` policy to predict what a
poke would feel for each rest-pose hypothesis. The named sets of pokes are in
:mod:`tacgraph_gym.sim.poke_catalogue`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from estimation.validate import check_finite, check_positive
from tacgraph_gym.sim.environment import EnvironmentConfig

__all__ = [
    "DEFAULT_POKE_REGION_M",
    "MAX_TILT_RAD",
    "MAX_FORCE_THRESHOLD_N",
    "POKE_ACTION_DIM",
    "POKE_START_DISTANCE_M",
    "WORLD_R_GRIPPER_HOME",
    "FreeTravel",
    "Poke",
    "free_travel",
    "free_travel_m",
]

#: Largest tilt a poke may have, rad.
MAX_TILT_RAD = np.deg2rad(35.0)
#: The default aim region ((x_min, x_max), (y_min, y_max)) in m: the plate in front of the
#: step's wall at x = 0, the wall's top edge and the step's top (see environment.py).
DEFAULT_POKE_REGION_M = EnvironmentConfig().poke_region_m()
#: Length of the action vector that :meth:`Poke.from_action` takes.
POKE_ACTION_DIM = 4
#: The largest poke force threshold, N: the elastic grasp holds the object a few mm off its
#: rest pose at 5 N, and lets it go well before 20 N.
MAX_FORCE_THRESHOLD_N = 20.0
#: World rotation of the gripper at home: approach axis (gripper +z) down, closing axis +y.
WORLD_R_GRIPPER_HOME = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
#: Every poke starts this far back from its target along its approach axis, m: well clear of
#: the environment whatever the object and the grasp.
POKE_START_DISTANCE_M = 0.2


@dataclass(frozen=True)
class Poke:
    """One poke: a guarded move of the gripper, defined in gripper terms only.

    The gripper tilts by ``tilt_rad`` from vertical toward ``azimuth_rad`` and moves along its
    own approach axis (gripper +z), which is aimed at the point of the environment under
    ``target_xy_m``; it starts ``POKE_START_DISTANCE_M`` back from that point and stops when
    the grasp force reaches ``force_threshold_n`` or after ``travel_limit_m`` past it. Where
    the held object touches, and after how much travel, depends on the object's true pose in
    hand: that is what a poke measures. Angles in rad, lengths in m, world frame.

    Attributes:
        tilt_rad: Tilt of the approach axis from vertical, in [0, MAX_TILT_RAD].
        azimuth_rad: Direction of the tilt in the world xy-plane, from +x toward +y.
        target_xy_m: (x, y) of the environment point the approach axis is aimed at.
        force_threshold_n: The poke stops when the grasp force's norm reaches this.
        travel_limit_m: The poke stops this far past the target at most.
    """

    tilt_rad: float
    azimuth_rad: float
    target_xy_m: tuple[float, float]
    force_threshold_n: float = 3.0
    travel_limit_m: float = 0.02

    def __post_init__(self):
        check_finite("Poke.tilt_rad", self.tilt_rad, ())
        check_finite("Poke.azimuth_rad", self.azimuth_rad, ())
        check_finite("Poke.target_xy_m", self.target_xy_m, (2,))
        check_finite("Poke.force_threshold_n", self.force_threshold_n, ())
        check_finite("Poke.travel_limit_m", self.travel_limit_m, ())
        if not 0.0 <= self.tilt_rad <= MAX_TILT_RAD + 1e-9:
            raise ValueError(
                f"Poke.tilt_rad must be in [0, {MAX_TILT_RAD:.3f}] rad, got {self.tilt_rad}"
            )
        check_positive("Poke.force_threshold_n", self.force_threshold_n)
        if self.force_threshold_n > MAX_FORCE_THRESHOLD_N:
            raise ValueError(
                f"Poke.force_threshold_n must be at most {MAX_FORCE_THRESHOLD_N:g} N (a gel pad's "
                f"grasp slips far beyond that), got {self.force_threshold_n}"
            )
        check_positive("Poke.travel_limit_m", self.travel_limit_m)

    @classmethod
    def random(
        cls, rng: np.random.Generator, force_range_n: tuple[float, float] | None = None
    ) -> Poke:
        """A poke of a uniformly random action over the default poke region.

        Draws the action (4 numbers) first, then, with ``force_range_n``, the force threshold
        uniformly from that range, N (else the default 3 N).
        """
        action = rng.uniform(-1.0, 1.0, POKE_ACTION_DIM)
        if force_range_n is None:
            return cls.from_action(action)
        return cls.from_action(action, force_threshold_n=float(rng.uniform(*force_range_n)))

    @property
    def direction_world(self) -> np.ndarray:
        """(3,) unit direction of motion: world -z tilted toward the azimuth."""
        s = np.sin(self.tilt_rad)
        return np.array(
            [s * np.cos(self.azimuth_rad), s * np.sin(self.azimuth_rad), -np.cos(self.tilt_rad)]
        )

    def world_R_gripper(self) -> np.ndarray:
        """(3, 3) the gripper's orientation during the poke: home, tilted toward the azimuth."""
        axis = np.cross([0.0, 0.0, -1.0], self.direction_world)
        norm = np.linalg.norm(axis)
        axis = axis / norm if norm > 1e-12 else np.array([1.0, 0.0, 0.0])
        return Rotation.from_rotvec(axis * self.tilt_rad).as_matrix() @ WORLD_R_GRIPPER_HOME

    def start_pose(self, target_world_m: np.ndarray) -> np.ndarray:
        """(4, 4) world_T_gripper where the poke starts, given its target on the environment.

        The approach axis runs through the (3,) target point (m, world frame),
        ``POKE_START_DISTANCE_M`` back from it. A pure function of the poke, so a policy can
        predict it.
        """
        start = np.eye(4)
        start[:3, :3] = self.world_R_gripper()
        start[:3, 3] = (
            np.asarray(target_world_m, float) - self.direction_world * POKE_START_DISTANCE_M
        )
        return start

    @classmethod
    def from_action(
        cls,
        action: np.ndarray,
        region_m: tuple[tuple[float, float], tuple[float, float]] = DEFAULT_POKE_REGION_M,
        force_threshold_n: float = 3.0,
    ) -> Poke:
        """Maps an action in [-1, 1]^4 to a poke.

        ``action = [tilt, azimuth, target_x, target_y]``: tilt from 0 (vertical) to
        ``MAX_TILT_RAD``, azimuth from -pi to pi, the target over ``region_m``
        (((x_min, x_max), (y_min, y_max)), m, world frame).

        Raises:
            ValueError: If the action has the wrong shape, is not finite, or leaves [-1, 1].
        """
        a = check_finite("poke action", action, (POKE_ACTION_DIM,))
        if np.any(np.abs(a) > 1.0 + 1e-6):
            raise ValueError(f"poke action must lie in [-1, 1]^{POKE_ACTION_DIM}, got {a}")
        a = np.clip(a, -1.0, 1.0)
        (x0, x1), (y0, y1) = region_m
        return cls(
            tilt_rad=float((a[0] + 1) / 2 * MAX_TILT_RAD),
            azimuth_rad=float(a[1] * np.pi),
            target_xy_m=(
                float(x0 + (a[2] + 1) / 2 * (x1 - x0)),
                float(y0 + (a[3] + 1) / 2 * (y1 - y0)),
            ),
            force_threshold_n=force_threshold_n,
        )


class FreeTravel(NamedTuple):
    """Where rigid moves of the object first meet the environment (see :func:`free_travel`).

    Attributes:
        travel_m: (P,) m, how far each pose can move along its direction before it touches;
            inf where it never does.
        contact_point_world: (P, 3) m, world frame, the first-touch point; NaN where none.
        contact_normal_world: (P, 3) unit, world frame, the contact normal at the touch,
            pointing out of the environment (the direction of the force on the object): the
            environment's face normal where an object vertex lands on it, minus the object's
            where an environment point does; NaN where none.
    """

    travel_m: np.ndarray
    contact_point_world: np.ndarray
    contact_normal_world: np.ndarray


def free_travel(
    object_mesh: trimesh.Trimesh,
    world_T_object: np.ndarray,
    environment_mesh: trimesh.Trimesh,
    direction_world: np.ndarray,
    tie_m: float = 1e-4,
    environment_points: np.ndarray | None = None,
    cull: bool = False,
) -> FreeTravel:
    """How far the object can translate along a direction before it meets the environment.

    Vertex rays both ways between the two meshes: each object vertex cast along the
    direction onto the environment, and each environment vertex cast back onto the object,
    so a corner touching a face is found either way (an edge crossing an edge is not, unless
    ``environment_points`` samples the edge: :meth:`TactileWorld.poke` backs off instead).
    The touch is the mean of the hits within ``tie_m`` of the first, weighted down linearly
    to 0 at ``tie_m`` (a face landing flat touches at many vertices at once, and a grasp that
    gives under the poke's force brings nearby ones into contact too), and its normal the
    same mean of their surface normals: the environment's face normal for an object vertex,
    minus the object's face normal for an environment point.

    Batched: P poses of one object, each with its own direction, in two ray casts.

    Args:
        object_mesh: The object, object frame, m.
        world_T_object: (4, 4) or (P, 4, 4) the object's pose(s).
        environment_mesh: The environment, world frame, m.
        direction_world: (3,) or (P, 3) unit direction(s) of motion, world frame.
        tie_m: Hits within this much more travel than the first share the touch, m
            (positive).
        environment_points: (M, 3) m, world frame, the points of the environment cast back
            onto the object (default: its vertices).
        cull: Cast only the rays that can matter: the object vertices whose travel to the
            environment's bounding box is within ``tie_m`` of the best travel found so
            far, and the environment points whose ray meets the object's bounding box.
            The same result up to rounding, in several times fewer rays for a long object;
            off by default, so that a single pose rounds as :meth:`TactileWorld.poke`
            expects.
    """
    world_T_object = np.asarray(world_T_object, float).reshape(-1, 4, 4)
    count = len(world_T_object)
    directions = np.array(np.broadcast_to(np.asarray(direction_world, float), (count, 3)))
    rotations, translations = world_T_object[:, :3, :3], world_T_object[:, :3, 3]
    if environment_points is None:
        environment_points = np.asarray(environment_mesh.vertices)
    environment_points = np.asarray(environment_points, float)

    # Environment points back onto the object (object frame), against the motion.
    object_R_world = np.ascontiguousarray(rotations.transpose(0, 2, 1))
    object_t_world = -np.matmul(object_R_world, translations[:, :, None])[:, :, 0]
    env_points = np.matmul(environment_points, rotations) + object_t_world[:, None]
    back = -np.matmul(object_R_world, directions[:, :, None])[:, :, 0]
    if cull:
        pose, point = _rays_meeting_bounds(object_mesh, env_points, back)
    else:
        pose, point = np.divmod(np.arange(count * len(environment_points)), len(environment_points))
    hits, index, faces = object_mesh.ray.intersects_location(
        env_points[pose, point], back[pose], multiple_hits=False
    )
    pose, point = pose[index], point[index]
    object_normals = np.asarray(object_mesh.face_normals)[faces]
    backward = _Hits(
        pose=pose,
        distance_m=_along(env_points[pose, point] - hits, pose, -back),
        point_world=environment_points[point],
        normal_world=-np.matmul(rotations[pose], object_normals[:, :, None])[:, :, 0],
    )

    # Object vertices onto the environment (world frame).
    vertices = np.asarray(object_mesh.vertices)
    origins = np.matmul(vertices, rotations.transpose(0, 2, 1)) + translations[:, None]
    env_normals = np.asarray(environment_mesh.face_normals)

    def cast(pose: np.ndarray, vertex: np.ndarray) -> _Hits:
        hits, index, faces = environment_mesh.ray.intersects_location(
            origins[pose, vertex], directions[pose], multiple_hits=False
        )
        pose, vertex = pose[index], vertex[index]
        along = _along(hits - origins[pose, vertex], pose, directions)
        return _Hits(pose, along, hits, env_normals[faces])

    if not cull:
        forward = [cast(*np.divmod(np.arange(count * len(vertices)), len(vertices)))]
    else:
        # The likeliest first touches first; then only the vertices that can still beat them.
        bound = _box_travel_m(origins, directions, environment_mesh.bounds)
        first = min(_CULL_FIRST, len(vertices))
        likeliest = np.argpartition(bound, first - 1, axis=1)[:, :first]
        forward = [cast(np.repeat(np.arange(count), first), likeliest.ravel())]
        best = np.full(count, np.inf)
        for cast_hits in (backward, forward[0]):
            np.minimum.at(best, cast_hits.pose, cast_hits.distance_m)
        rest = bound <= best[:, None] + tie_m
        rest[np.arange(count)[:, None], likeliest] = False
        forward.append(cast(*np.nonzero(rest)))
    return _first_touch(count, backward, *forward, tie_m=tie_m)


def free_travel_m(
    object_mesh: trimesh.Trimesh,
    world_T_object: np.ndarray,
    environment_mesh: trimesh.Trimesh,
    direction_world: np.ndarray,
) -> tuple[float, np.ndarray | None]:
    """:func:`free_travel` for one pose.

    Returns:
        The travel, m (inf if never), and the (3,) first-touch point, m, world frame (None if
        never).
    """
    result = free_travel(object_mesh, world_T_object, environment_mesh, direction_world)
    travel = float(result.travel_m[0])
    return travel, (result.contact_point_world[0] if np.isfinite(travel) else None)


#: With ``cull``, the vertices per pose cast first (those nearest the environment's box).
_CULL_FIRST = 4


class _Hits(NamedTuple):
    """Ray hits of one cast: the pose each belongs to, its travel, where, and the normal."""

    pose: np.ndarray
    distance_m: np.ndarray
    point_world: np.ndarray
    normal_world: np.ndarray


def _along(vectors: np.ndarray, pose: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Each (H, 3) row's component along its pose's direction in ``directions`` (P, 3).

    For one pose, one matrix-vector product: a BLAS product rounds differently from an
    elementwise sum, and the physics of :meth:`TactileWorld.poke` starts from this travel,
    so a single pose keeps the product's rounding.
    """
    if len(directions) == 1:
        return vectors @ directions[0]
    return np.einsum("ij,ij->i", vectors, directions[pose])


def _box_travel_m(origins: np.ndarray, directions: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """How far each origin moves along its direction before it enters a box, m.

    A lower bound on its travel to anything inside the box (a slab test, the box grown by a
    micrometre).

    Args:
        origins: (P, N, 3) m, the ray origins of P poses.
        directions: (P, 3) unit, each pose's direction.
        bounds: (2, 3) m, the box's lower and upper corners.

    Returns:
        (P, N) m, inf where the ray never enters the box.
    """
    low, high = bounds[0] - 1e-6, bounds[1] + 1e-6
    near = np.zeros(origins.shape[:2])
    far = np.full(origins.shape[:2], np.inf)
    # One (P, N) slab at a time: numpy reduces a last axis of 3 slowly. fmin and fmax skip
    # the NaN of 0 * inf (a ray parallel to a slab, starting on it); min and max round
    # nothing, so the order changes no bit.
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis in range(3):
            inverse = 1.0 / directions[:, axis, None]
            to_low = (low[axis] - origins[..., axis]) * inverse
            to_high = (high[axis] - origins[..., axis]) * inverse
            np.fmax(near, np.fmin(to_low, to_high), out=near)
            np.fmin(far, np.fmax(to_low, to_high), out=far)
    return np.where(far >= near, near, np.inf)


def _rays_meeting_bounds(
    object_mesh: trimesh.Trimesh, points: np.ndarray, directions: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The rays that can hit the object: those that meet its bounding box.

    Args:
        object_mesh: The object, object frame, m.
        points: (P, M, 3) m, the ray origins, object frame.
        directions: (P, 3) unit, each pose's direction, object frame.

    Returns:
        The (pose, point) indices of those rays.
    """
    pose, point = np.nonzero(np.isfinite(_box_travel_m(points, directions, object_mesh.bounds)))
    return pose, point


def _first_touch(count: int, *casts: _Hits, tie_m: float) -> FreeTravel:
    """Per pose, the least travel over every cast's hits, and where the touch is.

    The touch is the mean of the hits weighted by 1 - (their travel - the least) / tie_m,
    clipped at 0, so that the point moves continuously with the pose when a face or an edge
    lands nearly flat.
    """
    pose = np.concatenate([cast.pose for cast in casts])
    distance = np.concatenate([cast.distance_m for cast in casts])
    points = np.concatenate([cast.point_world for cast in casts])
    normals = np.concatenate([cast.normal_world for cast in casts])
    travel = np.full(count, np.inf)
    np.minimum.at(travel, pose, distance)
    weight = np.clip(1.0 - (distance - travel[pose]) / tie_m, 0.0, 1.0)

    def weighted_sum(values: np.ndarray) -> np.ndarray:  # per pose; float even without hits
        return np.bincount(pose, weight * values, count).astype(float)

    total = weighted_sum(np.ones(len(pose)))
    with np.errstate(invalid="ignore", divide="ignore"):
        point = np.stack([weighted_sum(points[:, i]) for i in range(3)], 1) / total[:, None]
        normal = np.stack([weighted_sum(normals[:, i]) for i in range(3)], 1)
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    none = total == 0
    point[none], normal[none] = np.nan, np.nan
    return FreeTravel(travel, point, normal)
