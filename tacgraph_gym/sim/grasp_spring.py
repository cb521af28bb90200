"""The elastic grasp: a 6-D linear spring-damper between the object and its rest pose in hand.

The two gel pads hold the object compliantly. We model the pair as one spring acting at the
grasp centre (the gripper origin, midway between the gels), expressed in the gripper frame:
the in-hand displacement ``in_hand_T = gripper_T_object @ inv(gripper_T_object_rest)`` (the
paper's δ_t) is resisted by ``F = -K_t t_δ`` applied at the displaced grasp centre and a couple
``τ = -K_r r_δ`` (r_δ the rotation vector of δ). With gravity off in the simulator the rest pose
is exactly the no-contact equilibrium, so the object returns to it when contact ends (the
paper's elastic-grasp assumption), and at quasi-static equilibrium the spring wrench balances
the contact wrench, which is what the pads transmit: the grasp wrench ``w_t``.

Why a spring and not finger contacts: a GelSight gel is a soft, nearly elastic layer; contact
with rigid fingers in Bullet would be stiff and stick-slip. The spring makes the compliance a
tunable, documented number (a 5 N poke moves the object about 1–3 mm and 1–5°, as a GelSight
Mini does) and the wrench exact.

The simulated mass and inertia are not the object's: the motion is quasi-static, so they are
chosen from the stiffness for a stable explicit integration (natural frequency ω_n with
ω_n·dt ≪ 1) and critical damping. Equilibria do not depend on them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from estimation.geometry.se3 import invert_pose


@dataclass(frozen=True)
class ElasticGraspConfig:
    """Stiffness of the gel grasp, about the grasp centre, in the gripper frame.

    Attributes:
        stiffness_n_per_m: Translational stiffness along gripper x, y (closing axis, normal
            to the gels, stiffer), z.
        stiffness_nm_per_rad: Rotational stiffness about gripper x, y, z. About y (in the gel
            plane, twisting the gel) is the softest.
        damping_ratio: 1 is critical damping for the simulated mass and inertia.
        natural_frequency_rad_s: Sets the simulated mass and inertia from the stiffest axis.
    """

    stiffness_n_per_m: tuple[float, float, float] = (2000.0, 4000.0, 2000.0)
    stiffness_nm_per_rad: tuple[float, float, float] = (1.2, 0.8, 1.2)
    damping_ratio: float = 1.0
    natural_frequency_rad_s: float = 120.0

    @property
    def sim_mass_kg(self) -> float:
        """The simulated mass, kg: the stiffest translation at ``natural_frequency_rad_s``."""
        return max(self.stiffness_n_per_m) / self.natural_frequency_rad_s**2

    @property
    def sim_inertia_kg_m2(self) -> float:
        """The simulated inertia, kg·m²: the stiffest rotation at ``natural_frequency_rad_s``."""
        return max(self.stiffness_nm_per_rad) / self.natural_frequency_rad_s**2


@dataclass(frozen=True)
class SpringState:
    """The spring's state at one instant, gripper frame.

    Attributes:
        in_hand_T: (4, 4) the in-hand displacement δ.
        grasp_wrench: (6,) [N, N·m] the elastic wrench the pads transmit: force on the object
            from the contact that the spring balances, then its torque about the gripper origin.
        force_world: (3,) N, spring force (elastic + damping) on the object, world frame.
        torque_com_world: (3,) N·m, spring torque about the object's centre of mass, world frame.
    """

    in_hand_T: np.ndarray
    grasp_wrench: np.ndarray
    force_world: np.ndarray
    torque_com_world: np.ndarray


class ElasticGrasp:
    """Evaluates the spring for given poses and velocities (no simulator state)."""

    def __init__(self, config: ElasticGraspConfig):
        self.config = config
        self._k_t = np.asarray(config.stiffness_n_per_m, float)
        self._k_r = np.asarray(config.stiffness_nm_per_rad, float)
        zeta = config.damping_ratio
        self._c_t = 2 * zeta * np.sqrt(self._k_t * config.sim_mass_kg)
        self._c_r = 2 * zeta * np.sqrt(self._k_r * config.sim_inertia_kg_m2)

    def state(
        self,
        world_T_gripper: np.ndarray,
        world_T_object: np.ndarray,
        gripper_T_object_rest: np.ndarray,
        com_world_m: np.ndarray,
        object_velocity: tuple[np.ndarray, np.ndarray],
        gripper_velocity: tuple[np.ndarray, np.ndarray],
    ) -> SpringState:
        """The spring wrench for the current poses.

        Args:
            world_T_gripper: (4, 4) gripper pose.
            world_T_object: (4, 4) object pose.
            gripper_T_object_rest: (4, 4) the rest pose o_r.
            com_world_m: (3,) the object's centre of mass, world frame.
            object_velocity: (linear velocity of the centre of mass, angular velocity), world.
            gripper_velocity: (linear velocity of the gripper origin, angular velocity), world.
        """
        # This runs at every simulator step: small-array numpy and math only (no scipy),
        # which keeps a poke inside its time budget.
        world_R_gripper = world_T_gripper[:3, :3]
        in_hand_T = (
            invert_pose(world_T_gripper) @ world_T_object @ invert_pose(gripper_T_object_rest)
        )
        grasp_p_center = in_hand_T[:3, 3]  # the displaced grasp centre, gripper frame
        rotvec = _rotvec(in_hand_T[:3, :3])

        elastic_force = -self._k_t * grasp_p_center
        elastic_torque = -self._k_r * rotvec
        grasp_wrench = -np.concatenate(
            [elastic_force, elastic_torque + _cross(grasp_p_center, elastic_force)]
        )

        # Damping acts on the velocity of the material point at the grasp centre, relative to
        # the gripper, so a gripper moving in free space carries the object without lag at rest.
        center_world = world_T_gripper[:3, 3] + world_R_gripper @ grasp_p_center
        v_object = object_velocity[0] + _cross(object_velocity[1], center_world - com_world_m)
        v_gripper = gripper_velocity[0] + _cross(
            gripper_velocity[1], center_world - world_T_gripper[:3, 3]
        )
        v_rel = world_R_gripper.T @ (v_object - v_gripper)
        w_rel = world_R_gripper.T @ (object_velocity[1] - gripper_velocity[1])
        force = elastic_force - self._c_t * v_rel
        torque = elastic_torque - self._c_r * w_rel

        force_world = world_R_gripper @ force
        torque_com_world = world_R_gripper @ torque + _cross(
            center_world - com_world_m, force_world
        )
        return SpringState(in_hand_T, grasp_wrench, force_world, torque_com_world)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two (3,) vectors (np.cross costs ~10x more on tiny arrays)."""
    a0, a1, a2 = a
    b0, b1, b2 = b
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _rotvec(rotation: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of a (3, 3) rotation matrix with angle below pi."""
    skew = np.array(
        [
            rotation[2, 1] - rotation[1, 2],
            rotation[0, 2] - rotation[2, 0],
            rotation[1, 0] - rotation[0, 1],
        ]
    )
    cos = max(-1.0, min(1.0, (rotation[0, 0] + rotation[1, 1] + rotation[2, 2] - 1.0) / 2.0))
    angle = math.acos(cos)
    sin = math.sin(angle)
    scale = 0.5 if sin < 1e-9 else angle / (2.0 * sin)
    return scale * skew
