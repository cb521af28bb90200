"""A thin PyBullet wrapper that names bodies instead of passing raw ids around.

One headless (``DIRECT``) client per instance, so several worlds can live in one process.
Bodies are added by name; poses are 4x4 ``world_T_body`` arrays of the body's *own* frame
(the mesh frame), never PyBullet's inertial frame, which this wrapper hides.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as pb
import trimesh

from estimation.cache import atomic_write, cache_dir
from estimation.geometry.se3 import invert_pose, make_pose, pose_from_pos_quat, pose_to_pos_quat

__all__ = ["COLLISION_MARGIN_M", "BulletSim", "ContactSummary"]

#: Bullet inflates convex shapes by a margin (1 mm by default, far too much for 3 mm
#: clearances); this one keeps contacts within 0.1 mm of the true surfaces while the solver
#: still sees contacts coming, m.
COLLISION_MARGIN_M = 5e-5
# Contact solver iterations per step.
_SOLVER_ITERATIONS = 50


def _write_compound_obj(parts: tuple[np.ndarray, ...]) -> Path:
    """Writes convex parts as one OBJ with an object per part (PyBullet hulls each one).

    The file name is the hash of the vertices, written atomically, so a killed process never
    leaves a half-written asset behind and concurrent workers share one file.
    """
    digest = hashlib.sha1()
    for part in parts:
        digest.update(np.ascontiguousarray(part, dtype=np.float64).tobytes())
    path = cache_dir("bullet") / f"{digest.hexdigest()[:20]}.obj"
    if path.exists():
        return path
    lines, base = [], 1
    for index, part in enumerate(parts):
        hull = trimesh.convex.convex_hull(part)
        lines.append(f"o part{index}")
        lines.extend(f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in hull.vertices)
        lines.extend(f"f {a + base} {b + base} {c + base}" for a, b, c in hull.faces)
        base += len(hull.vertices)
    atomic_write(path, lambda handle: handle.write("\n".join(lines) + "\n"), binary=False)
    return path


@dataclass(frozen=True)
class ContactSummary:
    """All contact points between two bodies summarised as one point and one force.

    Attributes:
        point_world: (3,) m, normal-force-weighted mean of the contact points (the midpoint
            of the two bodies' witness points), or None when there is no contact.
        force_world: (3,) N, total force on body A from body B (normal plus friction).
        torque_world: (3,) N·m, total torque on A from B about the world origin.
        max_penetration_m: Deepest penetration, m (>= 0).
        count: Number of contact points.
    """

    point_world: np.ndarray | None
    force_world: np.ndarray
    torque_world: np.ndarray
    max_penetration_m: float
    count: int


class BulletSim:
    """A headless PyBullet world without gravity (the grasp spring balances the object).

    Args:
        time_step_s: Simulator step, s.
    """

    def __init__(self, time_step_s: float = 1e-3):
        self._client: int | None = pb.connect(pb.DIRECT)
        pb.setGravity(0.0, 0.0, 0.0, physicsClientId=self._client)
        pb.setPhysicsEngineParameter(
            fixedTimeStep=time_step_s,
            numSolverIterations=_SOLVER_ITERATIONS,
            deterministicOverlappingPairs=1,
            physicsClientId=self._client,
        )
        self.time_step_s = time_step_s
        self._ids: dict[str, int] = {}
        self._body_T_inertial: dict[str, np.ndarray] = {}
        self._inertial_T_body: dict[str, np.ndarray] = {}

    # ----------------------------------------------------------------------------- bodies
    def _collision_shape(
        self, convex_parts: Sequence[np.ndarray], mesh: trimesh.Trimesh | None = None
    ) -> int:
        if convex_parts:
            path = _write_compound_obj(tuple(np.asarray(p, float) for p in convex_parts))
            return pb.createCollisionShape(
                pb.GEOM_MESH, fileName=str(path), physicsClientId=self._client
            )
        if mesh is None:
            raise ValueError("a body needs convex parts or a mesh")
        return pb.createCollisionShape(
            pb.GEOM_MESH,
            vertices=np.asarray(mesh.vertices).tolist(),
            indices=np.asarray(mesh.faces).reshape(-1).tolist(),
            flags=pb.GEOM_FORCE_CONCAVE_TRIMESH,
            physicsClientId=self._client,
        )

    def _visual_shape(self, mesh: trimesh.Trimesh | None, rgba: Sequence[float]) -> int:
        if mesh is None:
            return -1
        return pb.createVisualShape(
            pb.GEOM_MESH,
            vertices=np.asarray(mesh.vertices).tolist(),
            indices=np.asarray(mesh.faces).reshape(-1).tolist(),
            normals=np.asarray(mesh.vertex_normals).tolist(),
            rgbaColor=list(rgba),
            physicsClientId=self._client,
        )

    def _register(self, name: str, body_id: int, body_T_inertial: np.ndarray) -> None:
        if name in self._ids:
            raise ValueError(f"a body named {name!r} already exists")
        self._ids[name] = body_id
        self._body_T_inertial[name] = body_T_inertial
        self._inertial_T_body[name] = invert_pose(body_T_inertial)

    def add_static(
        self,
        name: str,
        convex_parts: Sequence[np.ndarray],
        mesh: trimesh.Trimesh | None = None,
        rgba: Sequence[float] = (0.6, 0.6, 0.6, 1.0),
        friction: float = 0.4,
    ) -> None:
        """Adds a fixed body whose frame is the world frame.

        Args:
            name: The body's name.
            convex_parts: (V_i, 3) vertex arrays of convex pieces; empty to use ``mesh`` as a
                concave triangle mesh (fine for static bodies in Bullet).
            mesh: Optional trimesh used for drawing (and collision when no parts are given).
            rgba: Its colour, 0-1.
            friction: Its Coulomb friction coefficient.
        """
        collision = self._collision_shape(convex_parts, mesh)
        body = pb.createMultiBody(
            0.0, collision, self._visual_shape(mesh, rgba), physicsClientId=self._client
        )
        pb.changeDynamics(
            body,
            -1,
            lateralFriction=friction,
            collisionMargin=COLLISION_MARGIN_M,
            physicsClientId=self._client,
        )
        self._register(name, body, np.eye(4))

    def add_dynamic(
        self,
        name: str,
        convex_parts: Sequence[np.ndarray],
        mesh: trimesh.Trimesh,
        mass_kg: float,
        inertia_kg_m2: float,
        center_of_mass_m: Sequence[float] | np.ndarray,
        rgba: Sequence[float] = (0.85, 0.55, 0.2, 1.0),
        friction: float = 0.4,
    ) -> None:
        """Adds a free rigid body with isotropic inertia about ``center_of_mass_m`` (body frame)."""
        collision = self._collision_shape(convex_parts, mesh)
        body = pb.createMultiBody(
            mass_kg,
            collision,
            self._visual_shape(mesh, rgba),
            baseInertialFramePosition=list(map(float, center_of_mass_m)),
            physicsClientId=self._client,
        )
        pb.changeDynamics(
            body,
            -1,
            lateralFriction=friction,
            collisionMargin=COLLISION_MARGIN_M,
            localInertiaDiagonal=[inertia_kg_m2] * 3,
            linearDamping=0.0,
            angularDamping=0.0,
            physicsClientId=self._client,
        )
        self._register(name, body, make_pose(translation_m=center_of_mass_m))

    def add_visual_box(
        self, name: str, half_extents_m: Sequence[float], rgba: Sequence[float]
    ) -> None:
        """Adds a box that is drawn but never collides (fingers, palm)."""
        visual = pb.createVisualShape(
            pb.GEOM_BOX,
            halfExtents=list(map(float, half_extents_m)),
            rgbaColor=list(rgba),
            physicsClientId=self._client,
        )
        body = pb.createMultiBody(0.0, -1, visual, physicsClientId=self._client)
        self._register(name, body, np.eye(4))

    def add_visual_mesh(self, name: str, mesh: trimesh.Trimesh, rgba: Sequence[float]) -> None:
        """Adds a mesh that is drawn but never collides (e.g. an estimated pose)."""
        body = pb.createMultiBody(
            0.0, -1, self._visual_shape(mesh, rgba), physicsClientId=self._client
        )
        self._register(name, body, np.eye(4))

    def color(self, name: str) -> tuple[float, ...]:
        """The body's RGBA colour, 0-1."""
        return pb.getVisualShapeData(self._ids[name], physicsClientId=self._client)[0][7]

    def set_color(self, name: str, rgba: Sequence[float]) -> None:
        """Sets the body's RGBA colour, 0-1."""
        pb.changeVisualShape(
            self._ids[name], -1, rgbaColor=list(rgba), physicsClientId=self._client
        )

    def save_state(self) -> int:
        """A snapshot of the whole simulation (bit for bit), for :meth:`restore_state`."""
        return pb.saveState(physicsClientId=self._client)

    def restore_state(self, state: int) -> None:
        """Restores and frees a snapshot from :meth:`save_state`."""
        pb.restoreState(state, physicsClientId=self._client)
        pb.removeState(state, physicsClientId=self._client)

    def body_id(self, name: str) -> int:
        """PyBullet's id of the body (what segmentation images hold)."""
        return self._ids[name]

    # ----------------------------------------------------------------------------- state
    def pose(self, name: str) -> np.ndarray:
        """``world_T_body`` of the body's own frame, (4, 4)."""
        position, quaternion = pb.getBasePositionAndOrientation(
            self._ids[name], physicsClientId=self._client
        )
        return pose_from_pos_quat(position, quaternion) @ self._inertial_T_body[name]

    def pose_and_center_of_mass(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`pose` and :meth:`center_of_mass_world` from one query of the simulator."""
        position, quaternion = pb.getBasePositionAndOrientation(
            self._ids[name], physicsClientId=self._client
        )
        world_T_body = pose_from_pos_quat(position, quaternion) @ self._inertial_T_body[name]
        return world_T_body, np.asarray(position)

    def set_pose(self, name: str, world_T_body: np.ndarray) -> None:
        """Moves the body to the (4, 4) ``world_T_body`` of its own frame, at rest."""
        position, quaternion = pose_to_pos_quat(world_T_body @ self._body_T_inertial[name])
        body = self._ids[name]
        pb.resetBasePositionAndOrientation(body, position, quaternion, physicsClientId=self._client)
        pb.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=self._client)

    def velocity(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(linear velocity of the centre of mass, angular velocity), world frame, m/s, rad/s."""
        linear, angular = pb.getBaseVelocity(self._ids[name], physicsClientId=self._client)
        return np.asarray(linear), np.asarray(angular)

    def center_of_mass_world(self, name: str) -> np.ndarray:
        """The body's (3,) centre of mass, m, world frame."""
        position, _ = pb.getBasePositionAndOrientation(
            self._ids[name], physicsClientId=self._client
        )
        return np.asarray(position)

    def apply_wrench(
        self,
        name: str,
        force_world: np.ndarray,
        torque_world: np.ndarray,
        com_world_m: np.ndarray,
    ) -> None:
        """Applies a force at the centre of mass and a torque, world frame, for the next step.

        Args:
            name: The body.
            force_world: (3,) N.
            torque_world: (3,) N·m.
            com_world_m: (3,) m, the body's centre of mass, where the force acts.
        """
        body = self._ids[name]
        pb.applyExternalForce(
            body,
            -1,
            np.asarray(force_world, float).tolist(),
            np.asarray(com_world_m, float).tolist(),
            pb.WORLD_FRAME,
            physicsClientId=self._client,
        )
        pb.applyExternalTorque(
            body,
            -1,
            np.asarray(torque_world, float).tolist(),
            pb.WORLD_FRAME,
            physicsClientId=self._client,
        )

    def step(self) -> None:
        """Advances the simulation by one time step."""
        pb.stepSimulation(physicsClientId=self._client)

    def detect_collisions(self) -> None:
        """Recomputes contact points without stepping (after bodies were moved by hand)."""
        pb.performCollisionDetection(physicsClientId=self._client)

    def _contact_data(self, name_a: str, name_b: str) -> tuple[np.ndarray, np.ndarray] | None:
        """The contact points of A with B as (N, 19) rows, and their (N, 3) forces on A, N."""
        points = pb.getContactPoints(
            self._ids[name_a], self._ids[name_b], physicsClientId=self._client
        )
        if not points:
            return None
        data = np.array(
            [(*c[5], *c[6], *c[7], c[8], c[9], c[10], *c[11], c[12], *c[13]) for c in points]
        )
        forces = (
            data[:, 10:11] * data[:, 6:9]
            - data[:, 11:12] * data[:, 12:15]
            - data[:, 15:16] * data[:, 16:19]
        )  # PyBullet reports friction as applied to body B along its friction directions
        return data, forces

    def contact_force(self, name_a: str, name_b: str) -> tuple[np.ndarray, float]:
        """The (3,) total force of B on A, N, world frame, and the deepest penetration, m.

        :meth:`contacts`'s ``force_world`` and ``max_penetration_m``, without the rest (a
        guarded move asks for them at every step).
        """
        found = self._contact_data(name_a, name_b)
        if found is None:
            return np.zeros(3), 0.0
        data, forces = found
        return forces.sum(axis=0), float(max(0.0, -data[:, 9].min()))

    def contacts(self, name_a: str, name_b: str) -> ContactSummary:
        """Summarises the contact points of body A with body B (forces on A)."""
        found = self._contact_data(name_a, name_b)
        if found is None:
            return ContactSummary(None, np.zeros(3), np.zeros(3), 0.0, 0)
        data, forces = found
        midpoints = 0.5 * (data[:, 0:3] + data[:, 3:6])
        normal = np.maximum(data[:, 10], 0.0)
        weights = normal / normal.sum() if normal.sum() > 0 else np.full(len(data), 1 / len(data))
        mean_point = weights @ midpoints
        force = forces.sum(axis=0)
        # Move the mean point onto the wrench's central axis (the nearest point whose force
        # alone gives the contacts' torque): exact for one patch or a line contact, whose
        # friction forces are not parallel; the paper's single-contact summary.
        torque_about_mean = np.cross(midpoints - mean_point, forces).sum(axis=0)
        force_sq = float(force @ force)
        if force_sq > 1e-12:
            mean_point = mean_point + np.cross(force, torque_about_mean) / force_sq
        return ContactSummary(
            point_world=mean_point,
            force_world=force,
            torque_world=np.cross(midpoints, forces).sum(axis=0),
            max_penetration_m=float(max(0.0, -data[:, 9].min())),
            count=len(data),
        )

    def closest_distance(self, name_a: str, name_b: str, max_distance_m: float) -> float:
        """Signed distance between two bodies (negative in penetration); inf beyond the bound."""
        points = pb.getClosestPoints(
            self._ids[name_a], self._ids[name_b], max_distance_m, physicsClientId=self._client
        )
        return min((c[8] for c in points), default=float("inf"))

    # ----------------------------------------------------------------------------- camera
    def camera_image(
        self, view: Sequence[float], projection: Sequence[float], width_px: int, height_px: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Renders with the CPU TinyRenderer (no OpenGL context).

        Returns:
            (H, W, 3) uint8 RGB, (H, W) OpenGL depth buffer in [0, 1], (H, W) int body ids.
        """
        _, _, rgba, depth, seg = pb.getCameraImage(
            width_px,
            height_px,
            viewMatrix=view,
            projectionMatrix=projection,
            renderer=pb.ER_TINY_RENDERER,
            lightDirection=[0.4, -0.6, 1.0],
            shadow=0,
            physicsClientId=self._client,
        )
        rgba = np.asarray(rgba, np.uint8).reshape(height_px, width_px, 4)
        return (
            rgba[..., :3],
            np.asarray(depth, float).reshape(height_px, width_px),
            np.asarray(seg).reshape(height_px, width_px),
        )

    def close(self) -> None:
        """Disconnects from PyBullet. Safe to call twice."""
        if self._client is not None:
            pb.disconnect(physicsClientId=self._client)
            self._client = None
