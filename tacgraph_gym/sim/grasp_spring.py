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

from dataclasses import dataclass

import numpy as np

from estimation.compiled import njit
from estimation.config_checks import check_fields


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

    def __post_init__(self) -> None:
        check_fields(
            self,
            positive=("stiffness_n_per_m", "stiffness_nm_per_rad", "natural_frequency_rad_s"),
            non_negative=("damping_ratio",),
        )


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
        self._gains = np.stack([self._k_t, self._k_r, self._c_t, self._c_r])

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
        in_hand_T, grasp_wrench, force_world, torque_com_world = _spring_kernel(
            np.ascontiguousarray(world_T_gripper, dtype=np.float64),
            np.ascontiguousarray(world_T_object, dtype=np.float64),
            np.ascontiguousarray(gripper_T_object_rest, dtype=np.float64),
            np.asarray(com_world_m, dtype=np.float64),
            np.asarray(object_velocity[0], dtype=np.float64),
            np.asarray(object_velocity[1], dtype=np.float64),
            np.asarray(gripper_velocity[0], dtype=np.float64),
            np.asarray(gripper_velocity[1], dtype=np.float64),
            self._gains,
        )
        return SpringState(in_hand_T, grasp_wrench, force_world, torque_com_world)


@njit
def _spring_kernel(
    world_T_gripper: np.ndarray,
    world_T_object: np.ndarray,
    gripper_T_object_rest: np.ndarray,
    com_world_m: np.ndarray,
    v_object: np.ndarray,
    w_object: np.ndarray,
    v_gripper: np.ndarray,
    w_gripper: np.ndarray,
    gains: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:meth:`ElasticGrasp.state`'s arithmetic, compiled: it runs at every simulator step.

    Args:
        world_T_gripper: (4, 4) gripper pose.
        world_T_object: (4, 4) object pose.
        gripper_T_object_rest: (4, 4) the rest pose o_r.
        com_world_m: (3,) m, the object's centre of mass, world frame.
        v_object: (3,) m/s, the object's centre-of-mass velocity, world frame.
        w_object: (3,) rad/s, the object's angular velocity, world frame.
        v_gripper: (3,) m/s, the gripper origin's velocity, world frame.
        w_gripper: (3,) rad/s, the gripper's angular velocity, world frame.
        gains: (4, 3) the stiffness k_t (N/m), k_r (N·m/rad), then the damping c_t, c_r,
            per gripper axis.

    Returns:
        in_hand_T (4, 4), grasp_wrench (6,), force_world (3,), torque_com_world (3,): the
        fields of :class:`SpringState`.
    """
    world_R_gripper = world_T_gripper[:3, :3]
    world_p_gripper = world_T_gripper[:3, 3]
    # in_hand_T = inv(world_T_gripper) @ world_T_object @ inv(gripper_T_object_rest), with
    # the rigid inverses written out (small loops: numba's ``@`` calls BLAS, slow at 3 x 3).
    gripper_T_object = np.eye(4)
    for i in range(3):
        for j in range(4):
            total = 0.0
            for k in range(3):
                total += world_R_gripper[k, i] * (
                    world_T_object[k, j] - (world_p_gripper[k] if j == 3 else 0.0)
                )
            gripper_T_object[i, j] = total
    rest_R = gripper_T_object_rest[:3, :3]
    rest_p = gripper_T_object_rest[:3, 3]
    in_hand_T = np.eye(4)
    for i in range(3):
        for j in range(3):
            total = 0.0
            for k in range(3):
                total += gripper_T_object[i, k] * rest_R[j, k]
            in_hand_T[i, j] = total
    for i in range(3):
        in_hand_T[i, 3] = gripper_T_object[i, 3] - (
            in_hand_T[i, 0] * rest_p[0] + in_hand_T[i, 1] * rest_p[1] + in_hand_T[i, 2] * rest_p[2]
        )
    center = in_hand_T[:3, 3].copy()  # the displaced grasp centre, gripper frame

    rotation = in_hand_T[:3, :3]
    skew = np.array(
        [
            rotation[2, 1] - rotation[1, 2],
            rotation[0, 2] - rotation[2, 0],
            rotation[1, 0] - rotation[0, 1],
        ]
    )
    cos = min(1.0, max(-1.0, (rotation[0, 0] + rotation[1, 1] + rotation[2, 2] - 1.0) / 2.0))
    angle = np.arccos(cos)
    sin = np.sin(angle)
    rotvec = (0.5 if sin < 1e-9 else angle / (2.0 * sin)) * skew

    elastic_force = -gains[0] * center
    elastic_torque = -gains[1] * rotvec
    grasp_wrench = np.empty(6)
    grasp_wrench[:3] = -elastic_force
    grasp_wrench[3:] = -(elastic_torque + _cross(center, elastic_force))

    # Damping acts on the velocity of the material point at the grasp centre, relative to
    # the gripper, so a gripper moving in free space carries the object without lag at rest.
    center_world = world_p_gripper + _rotate(world_R_gripper, center)
    v_center = v_object + _cross(w_object, center_world - com_world_m)
    v_held = v_gripper + _cross(w_gripper, center_world - world_p_gripper)
    v_rel = _rotate_back(world_R_gripper, v_center - v_held)
    w_rel = _rotate_back(world_R_gripper, w_object - w_gripper)
    force = elastic_force - gains[2] * v_rel
    torque = elastic_torque - gains[3] * w_rel

    force_world = _rotate(world_R_gripper, force)
    torque_com_world = _rotate(world_R_gripper, torque) + _cross(
        center_world - com_world_m, force_world
    )
    return in_hand_T, grasp_wrench, force_world, torque_com_world


@njit(inline="always")
def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


@njit(inline="always")
def _rotate(rotation: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``rotation @ v`` for a (3, 3) matrix and a (3,) vector."""
    out = np.empty(3)
    for i in range(3):
        out[i] = rotation[i, 0] * v[0] + rotation[i, 1] * v[1] + rotation[i, 2] * v[2]
    return out


@njit(inline="always")
def _rotate_back(rotation: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``rotation.T @ v`` for a (3, 3) matrix and a (3,) vector."""
    out = np.empty(3)
    for i in range(3):
        out[i] = rotation[0, i] * v[0] + rotation[1, i] * v[1] + rotation[2, i] * v[2]
    return out
