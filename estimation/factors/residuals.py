"""TacGraph's factors h1-h4 (paper section IV-C) as error functions with analytic Jacobians.

Each function returns the stacked residuals of one point set and, when asked, their
Jacobians. They work with any SDF (an object with ``value`` and ``value_and_gradient`` on
(N, 3) points); they are the reference the compiled kernels
(:mod:`estimation.factors.kernels`) are tested against and the path
:mod:`estimation.factors.gtsam_factors` takes for any SDF the kernels do not know. The
arithmetic on three-vectors and small point sets is in compiled helpers of
:mod:`estimation.factors.kernels`, where numpy's fixed cost per operation would dominate.

Tangent conventions (GTSAM's): a Pose3 ``T`` is perturbed on the right, ``T ⊕ ξ = T·Exp(ξ)``
with ``ξ = (ω, v)``, rotation first; a Point3 ``p ⊕ d = p + d``. Under ``o_r ⊕ ξ`` a point ``q``
seen in the object frame moves as ``q - ω × q - v`` and a point ``P`` fixed on the object moves
in the outer frame as ``R (P + ω × P + v)``; the Jacobians follow from these.

Variables: the rest pose ``o_r`` (gripper_T_object_rest), and per contact step the contact point
``c_t`` (world, m) and force ``f_t`` (world, N, on the object). Observations: the gripper pose
``g_t``, in-hand displacement ``δ_t`` and grasp wrench ``w_t``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from estimation.factors import kernels


def _sdf(sdf: Any, points_m: np.ndarray, with_gradient: bool):
    """(value, gradient or None) of ``sdf`` at points the factor computed itself.

    Through the SDF's unchecked ``evaluate_trusted`` where it has one (those of
    :mod:`estimation.geometry.sdf` do), else its checked ``value`` / ``value_and_gradient``.
    """
    trusted = getattr(sdf, "evaluate_trusted", None)
    if trusted is not None:
        return trusted(np.ascontiguousarray(points_m, dtype=np.float64), with_gradient)
    if with_gradient:
        return sdf.value_and_gradient(points_m)
    return sdf.value(points_m), None


# ----------------------------------------------------------------------------- h1
def geometric_consistency_error(
    rest_T: np.ndarray, gripper_p_points: np.ndarray, object_sdf: Any, jacobian: bool = False
) -> tuple[np.ndarray, np.ndarray | None]:
    """h1: the SDF of each observed point in the object frame, S_i = SDF(o_r⁻¹ P_i), m.

    Args:
        rest_T: (4, 4) rest pose o_r = gripper_T_object_rest.
        gripper_p_points: (N, 3) observed point cloud P (tactile, and vision moved into the
            gripper frame at t = 0), m.
        object_sdf: The object's SDF (``value_and_gradient`` on object-frame points).
        jacobian: Also return the Jacobian with respect to o_r.

    Returns:
        (N,) residuals, m, and with ``jacobian`` the (N, 6) Jacobian (else None).
    """
    rotation, translation = rest_T[:3, :3], rest_T[:3, 3]
    object_p = (gripper_p_points - translation) @ rotation
    if not jacobian:
        return _sdf(object_sdf, object_p, False)[0], None
    value, gradient = _sdf(object_sdf, object_p, True)
    return value, kernels.geometric_consistency_jacobian(gradient, object_p)


# ----------------------------------------------------------------------------- h2
def non_penetration_error(
    rest_T: np.ndarray,
    world_T_gripper: np.ndarray,
    in_hand_T: np.ndarray,
    object_p_samples: np.ndarray,
    environment_sdf: Any,
    jacobian: bool = False,
) -> tuple[np.ndarray, np.ndarray | None]:
    """h2: min(0, SDF_env(g δ o_r P_i)) for object surface samples P_i, m.

    Args:
        rest_T: (4, 4) rest pose o_r.
        world_T_gripper: (4, 4) g_t.
        in_hand_T: (4, 4) δ_t, gripper frame.
        object_p_samples: (N, 3) points on the object surface, object frame, m.
        environment_sdf: The environment's SDF (world-frame points).
        jacobian: Also return the Jacobian with respect to o_r.

    Returns:
        (N,) residuals, m, and with ``jacobian`` the (N, 6) Jacobian (else None).
    """
    return non_penetration_error_from_hand(
        rest_T, world_T_gripper @ in_hand_T, object_p_samples, environment_sdf, jacobian
    )


def non_penetration_error_from_hand(
    rest_T: np.ndarray,
    world_T_hand: np.ndarray,
    object_p_samples: np.ndarray,
    environment_sdf: Any,
    jacobian: bool = False,
) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`non_penetration_error` with g δ given as ``world_T_hand`` ((4, 4)).

    A factor's g δ is fixed, so its GTSAM glue forms it once.
    """
    world_T_object = world_T_hand @ rest_T
    rotation = world_T_object[:3, :3]
    world_p = object_p_samples @ rotation.T + world_T_object[:3, 3]
    if not jacobian:
        return np.minimum(0.0, _sdf(environment_sdf, world_p, False)[0]), None
    value, gradient = _sdf(environment_sdf, world_p, True)
    return kernels.h2_residual_and_jacobian(
        value, gradient, np.ascontiguousarray(rotation), object_p_samples
    )


# ----------------------------------------------------------------------------- h3
def contact_kinematics_error(
    rest_T: np.ndarray,
    world_p_contact: np.ndarray,
    world_T_gripper: np.ndarray,
    in_hand_T: np.ndarray,
    environment_sdf: Any,
    object_sdf: Any,
    jacobian: bool = False,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """h3: [SDF_env(c), SDF_obj((g δ o_r)⁻¹ c)], m: the contact lies on both surfaces.

    Args:
        rest_T: (4, 4) rest pose o_r.
        world_p_contact: (3,) contact point c, world frame, m.
        world_T_gripper: (4, 4) g_t.
        in_hand_T: (4, 4) δ_t, gripper frame.
        environment_sdf: The environment's SDF (world-frame points).
        object_sdf: The object's SDF (object-frame points).
        jacobian: Also return the Jacobians.

    Returns:
        (2,) residuals, m, and with ``jacobian`` the (2, 6) Jacobian in o_r and the (2, 3)
        one in c (else None, None).
    """
    world_T_hand = world_T_gripper @ in_hand_T
    return contact_kinematics_error_from_hand(
        rest_T, world_p_contact, world_T_hand, environment_sdf, object_sdf, jacobian
    )


def contact_kinematics_error_from_hand(
    rest_T: np.ndarray,
    world_p_contact: np.ndarray,
    world_T_hand: np.ndarray,
    environment_sdf: Any,
    object_sdf: Any,
    jacobian: bool = False,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """:func:`contact_kinematics_error` with g δ given as ``world_T_hand`` ((4, 4)).

    A factor's g δ is fixed, so its GTSAM glue forms it once.
    """
    contact = np.asarray(world_p_contact, float).reshape(1, 3)
    env_value, env_gradient = _sdf(environment_sdf, contact, True)
    # y = (g δ)⁻¹ c in the gripper frame; q = o_r⁻¹ y in the object frame.
    hand_p = (contact - world_T_hand[:3, 3]) @ world_T_hand[:3, :3]
    object_p = (hand_p - rest_T[:3, 3]) @ rest_T[:3, :3]
    obj_value, obj_gradient = _sdf(object_sdf, object_p, True)
    residual = np.array([env_value[0], obj_value[0]])
    if not jacobian:
        return residual, None, None
    jac_rest, jac_contact = kernels.h3_jacobians(
        env_gradient[0], obj_gradient[0], object_p[0], world_T_hand, rest_T
    )
    return residual, jac_rest, jac_contact


# ----------------------------------------------------------------------------- h4
def force_balance_error(
    world_p_contact: np.ndarray,
    world_f_contact: np.ndarray,
    world_T_gripper: np.ndarray,
    grasp_wrench: np.ndarray,
    jacobian: bool = False,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """h4: J(g⁻¹ c) f - w, the wrench of f at c minus the measured grasp wrench.

    The wrench is about the gripper origin, in gripper coordinates. Force rows in N, torque
    rows in N·m.

    Args:
        world_p_contact: (3,) contact point c, world frame, m.
        world_f_contact: (3,) contact force f on the object, world frame, N.
        world_T_gripper: (4, 4) g_t.
        grasp_wrench: (6,) measured grasp wrench w_t, gripper frame.
        jacobian: Also return the Jacobians.

    Returns:
        (6,) residuals, and with ``jacobian`` the (6, 3) Jacobians in c and in f (else
        None, None).
    """
    residual, jac_contact, jac_force = kernels.force_balance(
        np.ascontiguousarray(world_T_gripper, dtype=float),
        np.asarray(world_p_contact, float),
        np.asarray(world_f_contact, float),
        np.ascontiguousarray(grasp_wrench, dtype=float),
    )
    if not jacobian:
        return residual, None, None
    return residual, jac_contact, jac_force


# ----------------------------------------------------------------------------- robust loss
def huber_residual(
    residual: np.ndarray, jacobian: np.ndarray | None, threshold: float
) -> tuple[np.ndarray, np.ndarray | None]:
    """Per-element Huber loss as a least-squares residual, r' = sign(r) sqrt(2 ρ(r)).

    ρ(r) = r²/2 inside the threshold and threshold (|r| - threshold/2) outside, so that
    Σ r'²/2 is the Huber cost; the Jacobian is scaled by dr'/dr = threshold / |r'| outside.

    Args:
        residual: (N,) residuals.
        jacobian: (N, K) their Jacobian, or None.
        threshold: The Huber threshold, in the residual's unit; <= 0 leaves both as they are.

    Returns:
        The robust (N,) residuals and their (N, K) Jacobian (None where ``jacobian`` is).
    """
    if threshold <= 0:
        return residual, jacobian
    if jacobian is None:
        return kernels.huber(residual, np.zeros((len(residual), 0)), threshold)[0], None
    return kernels.huber(residual, jacobian, threshold)
