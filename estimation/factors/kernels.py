"""The factors' compiled (numba) arithmetic: per-factor helpers and whole-factor kernels.

iSAM2 and Levenberg-Marquardt call a factor's Python error function every time they
linearise or score it: tens of thousands of times an episode, a few points each. At that
size numpy's fixed cost per operation, not the arithmetic, decides the time, so the
arithmetic is written out here as loops over plain arrays, in two layers:

- helpers that :mod:`estimation.factors.residuals`' numpy error functions call on
  three-vectors and small point sets: :func:`geometric_consistency_jacobian`,
  :func:`h2_residual_and_jacobian`, :func:`h3_jacobians`, :func:`force_balance` (all of h4)
  and :func:`huber`;
- whole-factor kernels that evaluate h1, h2, h3 or a contact step's h2-h4 in one call, for
  TacGraph's default SDFs: the object's grid
  (:class:`~estimation.geometry.sdf_kernels.GridArrays`) and the environment's mesh by exact
  brute force (:class:`~estimation.geometry.sdf_kernels.MeshArrays`). They compute what the
  reference functions do, with the same helpers and SDF kernels, to rounding (the tests
  compare the two). Where a kernel cannot (a point off the object's grid, whose exact
  distance the reference path computes), it returns ``ok`` False and the factor takes the
  reference path.

Frames and tangent conventions as in :mod:`estimation.factors.residuals`. Compiled on first
use and cached on disk (:func:`estimation.compiled.njit`, whose cache also follows the SDF
kernels these call).
"""

from __future__ import annotations

import math

import numpy as np

from estimation import compiled
from estimation.geometry.sdf_kernels import (
    mesh_signed_distance,
    mesh_signed_distance_from,
    trilinear,
)


# ----------------------------------------------------------------------------- helpers
@compiled.njit
def geometric_consistency_jacobian(gradient, object_p):
    """h1's (N, 6) Jacobian in o_r from the SDF gradients at the object-frame points.

    δq = q × ω - v, so dS/dω = g × q and dS/dv = -g.

    Args:
        gradient: (N, 3) SDF gradients at ``object_p``.
        object_p: (N, 3) the observed points in the object frame, m.
    """
    jac = np.empty((len(object_p), 6))
    for n in range(len(object_p)):
        g, q = gradient[n], object_p[n]
        jac[n, 0] = g[1] * q[2] - g[2] * q[1]
        jac[n, 1] = g[2] * q[0] - g[0] * q[2]
        jac[n, 2] = g[0] * q[1] - g[1] * q[0]
        jac[n, 3], jac[n, 4], jac[n, 5] = -g[0], -g[1], -g[2]
    return jac


@compiled.njit
def h2_residual_and_jacobian(value, gradient, rotation, object_p):
    """h2's residual min(0, S) and its (N, 6) Jacobian in o_r, zero where S >= 0.

    δx = R (ω × P + v), so dS/dω = P × (Rᵀ g) and dS/dv = Rᵀ g.

    Args:
        value: (N,) environment SDF S at the world-frame samples, m.
        gradient: (N, 3) its gradients.
        rotation: (3, 3) R, the rotation of g δ o_r (world_T_object).
        object_p: (N, 3) the samples P, object frame, m.
    """
    residual = np.zeros(len(value))
    jac = np.zeros((len(value), 6))
    for n in range(len(value)):
        if value[n] >= 0.0:
            continue
        residual[n] = value[n]
        g0 = (
            rotation[0, 0] * gradient[n, 0]
            + rotation[1, 0] * gradient[n, 1]
            + rotation[2, 0] * gradient[n, 2]
        )
        g1 = (
            rotation[0, 1] * gradient[n, 0]
            + rotation[1, 1] * gradient[n, 1]
            + rotation[2, 1] * gradient[n, 2]
        )
        g2 = (
            rotation[0, 2] * gradient[n, 0]
            + rotation[1, 2] * gradient[n, 1]
            + rotation[2, 2] * gradient[n, 2]
        )
        p = object_p[n]
        jac[n, 0] = p[1] * g2 - p[2] * g1
        jac[n, 1] = p[2] * g0 - p[0] * g2
        jac[n, 2] = p[0] * g1 - p[1] * g0
        jac[n, 3], jac[n, 4], jac[n, 5] = g0, g1, g2
    return residual, jac


@compiled.njit
def h3_jacobians(env_gradient, obj_gradient, object_p, world_T_hand, rest_T):
    """h3's (2, 6) Jacobian in o_r and (2, 3) Jacobian in c.

    Row 0 (SDF_env(c)) depends on c alone, with gradient g_env; row 1 (SDF_obj(q)) moves as
    δq = q × ω - v under o_r and as (g δ o_r)ᵀ dc under c.

    Args:
        env_gradient: (3,) environment SDF gradient at c.
        obj_gradient: (3,) object SDF gradient at q.
        object_p: (3,) q = (g δ o_r)⁻¹ c, object frame, m.
        world_T_hand: (4, 4) g δ.
        rest_T: (4, 4) o_r.
    """
    jac_rest = np.zeros((2, 6))
    jac_rest[1, 0] = obj_gradient[1] * object_p[2] - obj_gradient[2] * object_p[1]
    jac_rest[1, 1] = obj_gradient[2] * object_p[0] - obj_gradient[0] * object_p[2]
    jac_rest[1, 2] = obj_gradient[0] * object_p[1] - obj_gradient[1] * object_p[0]
    jac_contact = np.empty((2, 3))
    for i in range(3):
        jac_rest[1, 3 + i] = -obj_gradient[i]
        jac_contact[0, i] = env_gradient[i]
    # Row 1 in c: g_obj · (R_hand R_rest)ᵀ dc.
    for i in range(3):
        total = 0.0
        for j in range(3):
            world_R_object_ij = 0.0
            for k in range(3):
                world_R_object_ij += world_T_hand[i, k] * rest_T[k, j]
            total += world_R_object_ij * obj_gradient[j]
        jac_contact[1, i] = total
    return jac_rest, jac_contact


@compiled.njit
def force_balance(world_T_gripper, world_p_contact, world_f_contact, grasp_wrench):
    """h4 and its Jacobians in c and f.

    With R = g's rotation, F = Rᵀ f and lever ℓ = Rᵀ (c - g's origin): the residual is
    [F; ℓ × F] - w, d/dc = [0; -[F]ₓ Rᵀ] and d/df = [Rᵀ; [ℓ]ₓ Rᵀ].

    Args:
        world_T_gripper: (4, 4) g, C-contiguous float64.
        world_p_contact: (3,) c, world frame, m.
        world_f_contact: (3,) f on the object, world frame, N.
        grasp_wrench: (6,) w, gripper frame (N, then N·m), C-contiguous float64.

    Returns:
        (residual (6,), Jacobian in c (6, 3), Jacobian in f (6, 3)).
    """
    force = np.empty(3)
    lever = np.empty(3)
    for i in range(3):
        force[i] = 0.0
        lever[i] = 0.0
        for k in range(3):
            force[i] += world_T_gripper[k, i] * world_f_contact[k]
            lever[i] += world_T_gripper[k, i] * (world_p_contact[k] - world_T_gripper[k, 3])
    residual = np.empty(6)
    for i in range(3):
        residual[i] = force[i] - grasp_wrench[i]
    residual[3] = lever[1] * force[2] - lever[2] * force[1] - grasp_wrench[3]
    residual[4] = lever[2] * force[0] - lever[0] * force[2] - grasp_wrench[4]
    residual[5] = lever[0] * force[1] - lever[1] * force[0] - grasp_wrench[5]
    force_skew = np.array(
        [[0.0, -force[2], force[1]], [force[2], 0.0, -force[0]], [-force[1], force[0], 0.0]]
    )
    lever_skew = np.array(
        [[0.0, -lever[2], lever[1]], [lever[2], 0.0, -lever[0]], [-lever[1], lever[0], 0.0]]
    )
    jac_contact = np.zeros((6, 3))
    jac_force = np.empty((6, 3))
    for i in range(3):
        for j in range(3):
            jac_force[i, j] = world_T_gripper[j, i]  # Rᵀ
            force_term = 0.0
            lever_term = 0.0
            for k in range(3):
                force_term += force_skew[i, k] * world_T_gripper[j, k]
                lever_term += lever_skew[i, k] * world_T_gripper[j, k]
            jac_contact[3 + i, j] = -force_term
            jac_force[3 + i, j] = lever_term
    return residual, jac_contact, jac_force


@compiled.njit
def huber(residual, jacobian, threshold):
    """Per-element Huber loss as a least-squares residual, and its scaled Jacobian.

    See :func:`estimation.factors.residuals.huber_residual`. Copies its inputs.

    Args:
        residual: (N,) residuals.
        jacobian: (N, K) their Jacobian (K may be 0).
        threshold: The Huber threshold, > 0, in the residual's unit.
    """
    robust = residual.copy()
    jacobian = jacobian.copy()
    for n in range(len(residual)):
        magnitude = abs(residual[n])
        if magnitude <= threshold:
            continue
        magnitude = math.sqrt(2.0 * threshold * magnitude - threshold * threshold)
        robust[n] = math.copysign(magnitude, residual[n])
        jacobian[n] *= threshold / magnitude
    return robust, jacobian


@compiled.njit
def _inverse_apply(a_T_b, a_p):
    """b_p = a_T_b⁻¹ a_p for (N, 3) points: Rᵀ (p - t)."""
    b_p = np.empty(a_p.shape)
    for n in range(a_p.shape[0]):
        for j in range(3):
            total = 0.0
            for k in range(3):
                total += (a_p[n, k] - a_T_b[k, 3]) * a_T_b[k, j]
            b_p[n, j] = total
    return b_p


# ----------------------------------------------------------------------------- whole factors
@compiled.njit
def geometric_consistency(rest_T, gripper_p_points, grid, huber_m, with_jacobian):
    """h1 with its per-point Huber kernel, on the object's grid.

    Args:
        rest_T: (4, 4) o_r.
        gripper_p_points: (N, 3) observed points, gripper frame, m.
        grid: The object's SDF grid, as
            :func:`~estimation.geometry.sdf_kernels.trilinear` takes it.
        huber_m: Huber threshold, m; 0 for none.
        with_jacobian: Whether to compute the Jacobian.

    Returns:
        (residual (N,), Jacobian in o_r (N, 6) or (0, 6), ok: False where a point is off
        the grid).
    """
    count = gripper_p_points.shape[0]
    object_p = _inverse_apply(rest_T, gripper_p_points)
    value = np.empty(count)
    gradient = np.empty((count if with_jacobian else 0, 3))
    on_grid = np.empty(count, dtype=np.bool_)
    inside = trilinear(grid, object_p, value, gradient, on_grid)
    if inside < count:
        return value, np.zeros((0, 6)), False
    if not with_jacobian:
        if huber_m > 0.0:
            value = huber(value, np.zeros((count, 0)), huber_m)[0]
        return value, np.zeros((0, 6)), True
    jacobian = geometric_consistency_jacobian(gradient, object_p)
    if huber_m > 0.0:
        value, jacobian = huber(value, jacobian, huber_m)
    return value, jacobian, True


@compiled.njit
def non_penetration(rest_T, world_T_hand, object_p_samples, first_faces, mesh, with_jacobian):
    """h2 = min(0, SDF_env(g δ o_r P_i)) at the object samples, exact by brute force.

    Args:
        rest_T: (4, 4) o_r.
        world_T_hand: (4, 4) g δ.
        object_p_samples: (N, 3) samples P, object frame, m.
        first_faces: (N,) int64 face each sample's search starts at (a speed hint only:
            :func:`~estimation.geometry.sdf_kernels.mesh_signed_distance_from`).
        mesh: The environment's mesh, as
            :func:`~estimation.geometry.sdf_kernels.mesh_signed_distance` takes it.
        with_jacobian: Whether to compute the Jacobian.

    Returns:
        (residual (N,), Jacobian in o_r (N, 6) or (0, 6)).
    """
    world_T_object = world_T_hand @ rest_T
    rotation = np.ascontiguousarray(world_T_object[:3, :3])
    count = object_p_samples.shape[0]
    world_p = np.empty((count, 3))
    for n in range(count):
        for i in range(3):
            total = world_T_object[i, 3]
            for k in range(3):
                total += rotation[i, k] * object_p_samples[n, k]
            world_p[n, i] = total
    value = np.empty(count)
    gradient = np.empty((count if with_jacobian else 0, 3))
    no_faces = np.zeros(0, dtype=np.int64)
    mesh_signed_distance_from(mesh, world_p, first_faces, value, gradient, no_faces)
    if with_jacobian:
        return h2_residual_and_jacobian(value, gradient, rotation, object_p_samples)
    return np.minimum(0.0, value), np.zeros((0, 6))


@compiled.njit
def contact_kinematics(rest_T, world_p_contact, world_T_hand, mesh, grid):
    """h3 = [SDF_env(c), SDF_obj((g δ o_r)⁻¹ c)] and its Jacobians.

    The Jacobians of two rows cost little, so they are always computed.

    Args:
        rest_T: (4, 4) o_r.
        world_p_contact: (3,) c, world frame, m.
        world_T_hand: (4, 4) g δ.
        mesh: The environment's mesh, as
            :func:`~estimation.geometry.sdf_kernels.mesh_signed_distance` takes it.
        grid: The object's SDF grid, as
            :func:`~estimation.geometry.sdf_kernels.trilinear` takes it.

    Returns:
        (residual (2,), Jacobian in o_r (2, 6), in c (2, 3), ok: False where the contact is
        off the object's grid).
    """
    contact = world_p_contact.reshape(1, 3)
    env_value = np.empty(1)
    env_gradient = np.empty((1, 3))
    mesh_signed_distance(mesh, contact, env_value, env_gradient)
    object_p = _inverse_apply(rest_T, _inverse_apply(world_T_hand, contact))
    obj_value = np.empty(1)
    obj_gradient = np.empty((1, 3))
    on_grid = np.empty(1, dtype=np.bool_)
    inside = trilinear(grid, object_p, obj_value, obj_gradient, on_grid)
    residual = np.array([env_value[0], obj_value[0]])
    if inside < 1:
        return residual, np.zeros((2, 6)), np.zeros((2, 3)), False
    jac_rest, jac_contact = h3_jacobians(
        env_gradient[0], obj_gradient[0], object_p[0], world_T_hand, rest_T
    )
    return residual, jac_rest, jac_contact, True


@compiled.njit
def stack_contact_step(r2, j2, r3, j3_rest, j3_contact, r4, j4_contact, j4_force, with_jacobian):
    """One contact step's residuals stacked [h2 (N); h3 (2); h4 (6)], and their Jacobians.

    The Jacobians are in o_r (N + 8, 6), c (N + 8, 3) and f (N + 8, 3), zero where a factor
    does not see the variable; without ``with_jacobian`` they are (0, k) arrays.
    """
    n = r2.shape[0]
    residual = np.empty(n + 8)
    residual[:n] = r2
    residual[n : n + 2] = r3
    residual[n + 2 :] = r4
    if not with_jacobian:
        return residual, np.zeros((0, 6)), np.zeros((0, 3)), np.zeros((0, 3))
    jac_rest = np.zeros((n + 8, 6))
    jac_rest[:n] = j2
    jac_rest[n : n + 2] = j3_rest
    jac_contact = np.zeros((n + 8, 3))
    jac_contact[n : n + 2] = j3_contact
    jac_contact[n + 2 :] = j4_contact
    jac_force = np.zeros((n + 8, 3))
    jac_force[n + 2 :] = j4_force
    return residual, jac_rest, jac_contact, jac_force


@compiled.njit
def contact_step(
    rest_T, world_p_contact, world_f_contact, world_T_hand, world_T_gripper, grasp_wrench,
    object_p_samples, first_faces, mesh, grid, with_jacobian,
):  # fmt: skip
    """h2, h3 and h4 of one contact step, stacked as :func:`stack_contact_step` does.

    Arguments as :func:`non_penetration`'s, :func:`contact_kinematics`' and
    :func:`force_balance`'s.

    Returns:
        (residual (N + 8,), Jacobians in o_r, c and f, ok: False where the contact is off the
        object's grid).
    """
    r2, j2 = non_penetration(
        rest_T, world_T_hand, object_p_samples, first_faces, mesh, with_jacobian
    )
    r3, j3_rest, j3_contact, ok = contact_kinematics(
        rest_T, world_p_contact, world_T_hand, mesh, grid
    )
    r4, j4_contact, j4_force = force_balance(
        world_T_gripper, world_p_contact, world_f_contact, grasp_wrench
    )
    residual, jac_rest, jac_contact, jac_force = stack_contact_step(
        r2, j2, r3, j3_rest, j3_contact, r4, j4_contact, j4_force, with_jacobian
    )
    return residual, jac_rest, jac_contact, jac_force, ok
