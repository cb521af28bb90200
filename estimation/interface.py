"""The one interface every estimator implements: TacGraph and the baselines alike.

An estimator is reset with the known meshes and the t = 0 observation, updated with each later
observation, and read through :class:`Estimate`. Everything is arrays and meshes: no simulator,
so the same code runs on logged real-robot data.
"""

from __future__ import annotations

import abc
import dataclasses
from dataclasses import dataclass, field

import numpy as np
import trimesh

from estimation.validate import check_finite, check_generator, check_rigid_transform


@dataclass(frozen=True, eq=False)
class Observation:
    """The estimator's inputs at one step (the paper's g_t, P, δ_t, w_t, b_t).

    Attributes:
        world_T_gripper: (4, 4) gripper pose g_t (proprioception).
        points_gripper: (N, 3) m, tactile point cloud P^T of both pads, gripper frame. Used at
            t = 0 (the rest grasp); later steps may pass an empty (0, 3) array.
        in_hand_T: (4, 4) in-hand displacement δ_t, gripper frame (identity at t = 0).
        grasp_wrench: (6,) [N, N·m] contact-caused wrench at the grasp, gripper frame, force
            then torque about the gripper origin.
        in_contact: Contact detected (b_t), e.g. from the wrench norm.
        gripper_gap_m: Distance between the two gel surfaces (the finger opening).
        vision_points_world: (M, 3) m external-camera cloud P^V at t = 0, or None.
    """

    world_T_gripper: np.ndarray
    points_gripper: np.ndarray
    in_hand_T: np.ndarray
    grasp_wrench: np.ndarray
    in_contact: bool
    gripper_gap_m: float
    vision_points_world: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.in_contact, bool | np.bool_):
            raise ValueError(
                f"Observation.in_contact must be True or False, got {self.in_contact!r}"
            )
        check_rigid_transform("Observation.world_T_gripper", self.world_T_gripper)
        check_rigid_transform("Observation.in_hand_T", self.in_hand_T)
        check_finite("Observation.points_gripper", self.points_gripper, (-1, 3))
        check_finite("Observation.grasp_wrench", self.grasp_wrench, (6,))
        gap = check_finite("Observation.gripper_gap_m", self.gripper_gap_m, ())
        if gap <= 0:
            raise ValueError(f"Observation.gripper_gap_m must be positive, got {gap}")
        if self.vision_points_world is not None:
            check_finite("Observation.vision_points_world", self.vision_points_world, (-1, 3))


@dataclass(frozen=True, eq=False)
class Particle:
    """One rest-pose hypothesis after an update.

    Attributes:
        gripper_T_object_rest: (4, 4) its rest pose o_r^k.
        cost: Its factor-graph cost H (or the estimator's own score; lower is better).
        weight: Normalised weight, proportional to exp(-H) for TacGraph; sums to 1.
    """

    gripper_T_object_rest: np.ndarray
    cost: float
    weight: float


@dataclass(frozen=True, eq=False)
class Estimate:
    """An estimator's output after an update.

    Attributes:
        gripper_T_object_rest: (4, 4) rest pose estimate o_r*.
        world_T_object: (4, 4) object pose o_t = g_t δ_t o_r* at the latest step.
        contact_point_world: (3,) m contact point c_t at the latest step, or None.
        contact_force_world: (3,) N contact force f_t (on the object), or None.
        rest_covariance: (6, 6) marginal covariance of o_r (tangent order: rotation rad,
            then translation m, about the estimate, gripper frame), or None if unknown.
        particles: Every hypothesis with its cost and weight, best first.
        trusted: False when the estimator could not produce a sound estimate (every
            particle diverged, degenerate input); the pose is then a best guess.
        t: The step this estimate is for.
    """

    gripper_T_object_rest: np.ndarray
    world_T_object: np.ndarray
    contact_point_world: np.ndarray | None
    contact_force_world: np.ndarray | None
    rest_covariance: np.ndarray | None
    particles: tuple[Particle, ...] = field(default_factory=tuple)
    trusted: bool = True
    t: int = 0


@dataclass(frozen=True, eq=False)
class Scene:
    """The known geometry an estimator is reset with.

    Attributes:
        object_mesh: Watertight mesh of the grasped object, object frame, m.
        environment_mesh: Watertight mesh of the static environment, world frame, m.
    """

    object_mesh: trimesh.Trimesh
    environment_mesh: trimesh.Trimesh

    def __post_init__(self) -> None:
        for name in ("object_mesh", "environment_mesh"):
            mesh = getattr(self, name)
            if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
                raise ValueError(f"Scene.{name} must be a non-empty trimesh.Trimesh")
            if not mesh.is_watertight:
                raise ValueError(
                    f"Scene.{name} is not watertight: signed distances need a closed surface "
                    "(repair it with trimesh.repair.fill_holes or a mesh tool)"
                )


class Estimator(abc.ABC):
    """Base class: subclasses implement :meth:`_reset` and :meth:`_update`."""

    #: Short name used on the command line and in tables.
    name: str = "estimator"

    def __init__(self) -> None:
        self._estimate: Estimate | None = None

    def reset(self, scene: Scene, observation: Observation, rng: np.random.Generator) -> Estimate:
        """Starts a new episode from the t = 0 observation (rest grasp, no contact)."""
        if not isinstance(scene, Scene):
            raise TypeError(f"scene must be an estimation.interface.Scene, got {type(scene)}")
        if not isinstance(observation, Observation):
            raise TypeError(f"observation must be an Observation, got {type(observation)}")
        check_generator("rng", rng)
        if len(observation.points_gripper) == 0 and observation.vision_points_world is None:
            raise ValueError(
                "the t = 0 observation has no points: give a tactile point cloud (or a vision "
                "cloud); the rest pose cannot be estimated from nothing"
            )
        self._estimate = _distrust_far(self._reset(scene, observation, rng))
        return self._estimate

    def update(self, observation: Observation) -> Estimate:
        """Adds one later observation (a poke) and returns the new estimate."""
        if self._estimate is None:
            raise RuntimeError(f"{self.name}: update() before reset(); call reset() first")
        if not isinstance(observation, Observation):
            raise TypeError(f"observation must be an Observation, got {type(observation)}")
        self._estimate = _distrust_far(self._update(observation))
        return self._estimate

    @property
    def estimate(self) -> Estimate:
        """The latest estimate.

        Raises:
            RuntimeError: Before :meth:`reset`.
        """
        if self._estimate is None:
            raise RuntimeError(f"{self.name}: no estimate before reset()")
        return self._estimate

    @abc.abstractmethod
    def _reset(
        self, scene: Scene, observation: Observation, rng: np.random.Generator
    ) -> Estimate: ...

    @abc.abstractmethod
    def _update(self, observation: Observation) -> Estimate: ...


#: An object held between two pads lies within this distance of the gripper origin, m; an
#: estimate beyond it has diverged (or came from inputs in the wrong units or frame).
MAX_IN_HAND_M = 0.25


def _distrust_far(estimate: Estimate) -> Estimate:
    """``estimate``, marked untrusted if its rest pose is outside the gripper's reach."""
    offset_m = float(np.linalg.norm(estimate.gripper_T_object_rest[:3, 3]))
    if estimate.trusted and not offset_m <= MAX_IN_HAND_M:
        return dataclasses.replace(estimate, trusted=False)
    return estimate
