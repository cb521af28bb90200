"""TacGraph's factors (paper section IV-C), as pure error functions with analytic Jacobians.

Each error function returns the stacked residuals of one point set and, when asked, their
Jacobians; a few lines of GTSAM glue (``*_factor``) wrap each one in a ``gtsam.CustomFactor``.

Tangent conventions (GTSAM's): a Pose3 ``T`` is perturbed on the right, ``T ⊕ ξ = T·Exp(ξ)``
with ``ξ = (ω, v)``, rotation first; a Point3 ``p ⊕ d = p + d``. Under ``o_r ⊕ ξ`` a point ``q``
seen in the object frame moves as ``q - ω × q - v`` and a point ``P`` fixed on the object moves
in the outer frame as ``R (P + ω × P + v)``; the Jacobians below follow from these.

Variables: the rest pose ``o_r`` (gripper_T_object_rest), and per contact step the contact point
``c_t`` (world, m) and force ``f_t`` (world, N, on the object). Observations: the gripper pose
``g_t``, in-hand displacement ``δ_t`` and grasp wrench ``w_t``.
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N, 3) arrays (np.cross's axis handling costs more than the
    arithmetic on the small arrays these factors see)."""
    return np.column_stack(
        [
            a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
        ]
    )


def _skew(v: np.ndarray) -> np.ndarray:
    """(3,) vector to its (3, 3) cross-product matrix: skew(a) @ b = a × b."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


# ----------------------------------------------------------------------------- h1
def geometric_consistency_error(
    rest_T: np.ndarray, gripper_p_points: np.ndarray, object_sdf, jacobian=False
):
    """h1: the SDF of each observed point in the object frame, S_i = SDF(o_r⁻¹ P_i), m.

    Args:
        rest_T: (4, 4) rest pose o_r = gripper_T_object_rest.
        gripper_p_points: (N, 3) observed point cloud P (tactile, and vision moved into the
            gripper frame at t = 0), m.
        object_sdf: The object's SDF (``value_and_gradient`` on object-frame points).
        jacobian: Also return the (N, 6) Jacobian with respect to o_r.
    """
    rotation, translation = rest_T[:3, :3], rest_T[:3, 3]
    object_p = (gripper_p_points - translation) @ rotation
    if not jacobian:
        return object_sdf.value(object_p), None
    value, gradient = object_sdf.value_and_gradient(object_p)
    # δq = q × ω - v, so dS/dω = g × q and dS/dv = -g.
    return value, np.hstack([_cross(gradient, object_p), -gradient])


# ----------------------------------------------------------------------------- h2
def non_penetration_error(
    rest_T: np.ndarray,
    world_T_gripper: np.ndarray,
    in_hand_T: np.ndarray,
    object_p_samples: np.ndarray,
    environment_sdf,
    jacobian=False,
):
    """h2: min(0, SDF_env(g δ o_r P_i)) for object surface samples P_i, m.

    Args:
        rest_T: (4, 4) rest pose o_r.
        world_T_gripper: (4, 4) g_t.
        in_hand_T: (4, 4) δ_t, gripper frame.
        object_p_samples: (N, 3) points on the object surface, object frame, m.
        environment_sdf: The environment's SDF (world-frame points).
        jacobian: Also return the (N, 6) Jacobian with respect to o_r.
    """
    world_T_object = world_T_gripper @ in_hand_T @ rest_T
    rotation = world_T_object[:3, :3]
    world_p = object_p_samples @ rotation.T + world_T_object[:3, 3]
    if not jacobian:
        return np.minimum(0.0, environment_sdf.value(world_p)), None
    value, gradient = environment_sdf.value_and_gradient(world_p)
    active = value < 0.0
    # δx = R (ω × P + v), so dS/dω = P × (R^T g) and dS/dv = R^T g.
    object_gradient = gradient @ rotation
    jac = np.hstack([_cross(object_p_samples, object_gradient), object_gradient])
    jac[~active] = 0.0
    return np.where(active, value, 0.0), jac


# ----------------------------------------------------------------------------- h3
def contact_kinematics_error(
    rest_T: np.ndarray,
    world_p_contact: np.ndarray,
    world_T_gripper: np.ndarray,
    in_hand_T: np.ndarray,
    environment_sdf,
    object_sdf,
    jacobian=False,
):
    """h3: [SDF_env(c), SDF_obj((g δ o_r)⁻¹ c)], m: the contact lies on both surfaces.

    Returns:
        (2,) residuals, and with ``jacobian`` the (2, 6) Jacobian in o_r and (2, 3) in c.
    """
    contact = np.asarray(world_p_contact, float).reshape(1, 3)
    env_value, env_gradient = environment_sdf.value_and_gradient(contact)
    # y = (g δ)⁻¹ c in the gripper frame; q = o_r⁻¹ y in the object frame.
    world_T_hand = world_T_gripper @ in_hand_T
    hand_p = (contact - world_T_hand[:3, 3]) @ world_T_hand[:3, :3]
    object_p = (hand_p - rest_T[:3, 3]) @ rest_T[:3, :3]
    obj_value, obj_gradient = object_sdf.value_and_gradient(object_p)
    residual = np.array([env_value[0], obj_value[0]])
    if not jacobian:
        return residual, None, None
    jac_rest = np.zeros((2, 6))
    jac_rest[1, :3] = _cross(obj_gradient, object_p)[0]
    jac_rest[1, 3:] = -obj_gradient[0]
    world_R_object = world_T_hand[:3, :3] @ rest_T[:3, :3]
    jac_contact = np.vstack([env_gradient[0], obj_gradient[0] @ world_R_object.T])
    return residual, jac_rest, jac_contact


# ----------------------------------------------------------------------------- h4
def force_balance_error(
    world_p_contact: np.ndarray,
    world_f_contact: np.ndarray,
    world_T_gripper: np.ndarray,
    grasp_wrench: np.ndarray,
    jacobian=False,
):
    """h4: J(g⁻¹ c) f - w: the wrench of f at c, about the gripper origin in gripper
    coordinates, minus the measured grasp wrench. Force rows in N, torque rows in N·m.

    Returns:
        (6,) residuals, and with ``jacobian`` the (6, 3) Jacobians in c and in f.
    """
    gripper_R_world = world_T_gripper[:3, :3].T
    force = gripper_R_world @ np.asarray(world_f_contact, float)
    lever = gripper_R_world @ (np.asarray(world_p_contact, float) - world_T_gripper[:3, 3])
    predicted = np.concatenate([force, _cross(lever[None], force[None])[0]])
    residual = predicted - grasp_wrench
    if not jacobian:
        return residual, None, None
    force_skew = _skew(force)
    lever_skew = _skew(lever)
    jac_contact = np.vstack([np.zeros((3, 3)), -force_skew @ gripper_R_world])
    jac_force = np.vstack([gripper_R_world, lever_skew @ gripper_R_world])
    return residual, jac_contact, jac_force


# ----------------------------------------------------------------------------- GTSAM glue
def _pose(values, key) -> np.ndarray:
    return values.atPose3(key).matrix()


def huber_residual(residual: np.ndarray, jacobian: np.ndarray | None, threshold: float):
    """Per-element Huber loss as a least-squares residual: r' = sign(r) sqrt(2 ρ(r)), where
    ρ(r) = r²/2 inside the threshold and threshold (|r| - threshold/2) outside, so that
    Σ r'²/2 is the Huber cost; the Jacobian is scaled by dr'/dr = threshold / |r'| outside."""
    if threshold <= 0:
        return residual, jacobian
    outside = np.abs(residual) > threshold
    if not outside.any():
        return residual, jacobian
    robust = residual.copy()
    magnitude = np.sqrt(2 * threshold * np.abs(residual[outside]) - threshold**2)
    robust[outside] = np.sign(residual[outside]) * magnitude
    if jacobian is not None:
        jacobian = jacobian.copy()
        jacobian[outside] *= (threshold / magnitude)[:, None]
    return robust, jacobian


def _h1(points, sdf, huber_m, this, values, H):
    residual, jac = geometric_consistency_error(
        _pose(values, this.keys()[0]), points, sdf, H is not None
    )
    residual, jac = huber_residual(residual, jac, huber_m)
    if H is not None:
        H[0] = jac
    return residual


def _h2(world_T_gripper, in_hand_T, samples, sdf, this, values, H):
    residual, jac = non_penetration_error(
        _pose(values, this.keys()[0]), world_T_gripper, in_hand_T, samples, sdf, H is not None
    )
    if H is not None:
        H[0] = jac
    return residual


def _h3(world_T_gripper, in_hand_T, env_sdf, obj_sdf, this, values, H):
    keys = this.keys()
    residual, jac_rest, jac_contact = contact_kinematics_error(
        _pose(values, keys[0]),
        values.atPoint3(keys[1]),
        world_T_gripper,
        in_hand_T,
        env_sdf,
        obj_sdf,
        H is not None,
    )
    if H is not None:
        H[0], H[1] = jac_rest, jac_contact
    return residual


def _h4(world_T_gripper, wrench, this, values, H):
    keys = this.keys()
    residual, jac_contact, jac_force = force_balance_error(
        values.atPoint3(keys[0]), values.atPoint3(keys[1]), world_T_gripper, wrench, H is not None
    )
    if H is not None:
        H[0], H[1] = jac_contact, jac_force
    return residual


def geometric_consistency_factor(
    rest_key, gripper_p_points, object_sdf, sigma_m: float, huber_k: float = 0.0
):
    """h1 as a CustomFactor; ``huber_k`` > 0 makes each point's loss Huber (threshold in
    sigmas). GTSAM's robust noise models reweight a factor's whole stacked error, so the
    per-point kernel is applied in the residual instead (see :func:`huber_residual`)."""
    noise = gtsam.noiseModel.Isotropic.Sigma(len(gripper_p_points), sigma_m)
    error = partial(_h1, gripper_p_points, object_sdf, huber_k * sigma_m)
    return gtsam.CustomFactor(noise, [rest_key], error)


def non_penetration_factor(
    rest_key, world_T_gripper, in_hand_T, object_p_samples, environment_sdf, sigma_m: float
):
    noise = gtsam.noiseModel.Isotropic.Sigma(len(object_p_samples), sigma_m)
    error = partial(_h2, world_T_gripper, in_hand_T, object_p_samples, environment_sdf)
    return gtsam.CustomFactor(noise, [rest_key], error)


def contact_kinematics_factor(
    rest_key, contact_key, world_T_gripper, in_hand_T, environment_sdf, object_sdf, sigma_m: float
):
    noise = gtsam.noiseModel.Isotropic.Sigma(2, sigma_m)
    error = partial(_h3, world_T_gripper, in_hand_T, environment_sdf, object_sdf)
    return gtsam.CustomFactor(noise, [rest_key, contact_key], error)


def force_balance_factor(
    contact_key, force_key, world_T_gripper, grasp_wrench, sigma_n: float, sigma_nm: float
):
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_n] * 3 + [sigma_nm] * 3))
    error = partial(_h4, world_T_gripper, np.asarray(grasp_wrench, float))
    return gtsam.CustomFactor(noise, [contact_key, force_key], error)
