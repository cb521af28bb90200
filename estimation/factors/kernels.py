"""h1-h3, and a contact step's h2-h4, each as one compiled call, for TacGraph's default SDFs.

iSAM2 and Levenberg-Marquardt call a factor's Python error function every time they
linearise or score it: tens of thousands of times an episode, a few points each. Through
:mod:`estimation.factors.residuals`' reference path a call crosses half a dozen Python layers and
small numpy operations (the pose applied to the points, the SDF's dispatch, the Jacobian's
kernel, the Huber kernel), about 60 us for h3 at one contact point, where the arithmetic is
about 2 us. Here each factor's whole evaluation is one numba function on plain arrays: the
object's grid (:class:`estimation.geometry.sdf.SignedDistanceField`) and the environment's faces
(:class:`estimation.geometry.sdf.ExactSignedDistance` by brute force), so a call costs GTSAM's own
Python round trip (~10 us) and little more.

They compute what the reference path does, with the same kernels
(:mod:`estimation.geometry.sdf_kernels`, :mod:`estimation.factors.residuals`), to rounding (tests compare the
two). Each returns ``ok`` False where it cannot: a point off the object's grid, whose exact
distance the reference path's fallback computes; the factor then takes that path.

Grid arguments (``grid``): the object SDF's ``flat_values, strides, last_cell, last_node,
origin_m, inv_voxel`` (:meth:`estimation.geometry.sdf.SignedDistanceField.kernel_arrays`); mesh
arguments (``mesh``): the environment's ``vertices_m, faces, feature_normals, on_surface_m``
(:meth:`estimation.geometry.sdf.ExactSignedDistance.kernel_arrays`). Frames and conventions as in
:mod:`estimation.factors.residuals`.

Compiled on first use and cached on disk (numba's ``cache=True``). numba keys each cache
entry on its own file only: after editing a kernel these call from another module
(``estimation.geometry.sdf_kernels``, ``estimation.factors.residuals``), delete ``estimation/__pycache__`` or
touch this file, or the old one stays compiled in (the tests that compare this path with the
reference one would then fail).
"""

from __future__ import annotations

import numba
import numpy as np

from estimation.factors.residuals import (
    _force_balance,
    _h2_residual_and_jacobian,
    _h3_jacobians,
    _huber,
    geometric_consistency_jacobian,
)
from estimation.geometry.sdf_kernels import (
    mesh_signed_distance,
    mesh_signed_distance_from,
    trilinear,
)


@numba.njit(cache=True)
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


@numba.njit(cache=True)
def geometric_consistency(
    rest_T, gripper_p_points, flat_values, strides, last_cell, last_node, origin_m, inv_voxel,
    huber_m, with_jacobian,
):  # fmt: skip
    """h1 with its per-point Huber kernel (``huber_m`` <= 0: none).

    Returns:
        (residual (N,), Jacobian (N, 6) or (0, 6), ok).
    """
    count = gripper_p_points.shape[0]
    object_p = _inverse_apply(rest_T, gripper_p_points)
    value = np.empty(count)
    gradient = np.empty((count if with_jacobian else 0, 3))
    on_grid = np.empty(count, dtype=np.bool_)
    inside = trilinear(flat_values, strides, last_cell, last_node, origin_m, inv_voxel,
                       object_p, value, gradient, on_grid)  # fmt: skip
    if inside < count:
        return value, np.zeros((0, 6)), False
    if not with_jacobian:
        if huber_m > 0.0:
            value = _huber(value, np.zeros((count, 0)), huber_m)[0]
        return value, np.zeros((0, 6)), True
    jacobian = geometric_consistency_jacobian(gradient, object_p)
    if huber_m > 0.0:
        value, jacobian = _huber(value, jacobian, huber_m)
    return value, jacobian, True


@numba.njit(cache=True)
def non_penetration(
    rest_T, world_T_hand, object_p_samples, first_faces, vertices_m, faces, feature_normals,
    on_surface_m, with_jacobian,
):  # fmt: skip
    """h2 = min(0, SDF_env(g δ o_r P_i)) at the object samples, exact by brute force, each
    sample's search started at face ``first_faces[i]`` ((N,) int64: a speed hint only, see
    :func:`estimation.geometry.sdf_kernels.mesh_signed_distance_from`).

    Returns:
        (residual (N,), Jacobian (N, 6) or (0, 6)).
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
    mesh_signed_distance_from(vertices_m, faces, feature_normals, on_surface_m, world_p,
                              first_faces, value, gradient, no_faces)  # fmt: skip
    if with_jacobian:
        return _h2_residual_and_jacobian(value, gradient, rotation, object_p_samples)
    return np.minimum(0.0, value), np.zeros((0, 6))


@numba.njit(cache=True)
def contact_kinematics(
    rest_T, world_p_contact, world_T_hand, vertices_m, faces, feature_normals, on_surface_m,
    flat_values, strides, last_cell, last_node, origin_m, inv_voxel,
):  # fmt: skip
    """h3 = [SDF_env(c), SDF_obj((g δ o_r)⁻¹ c)] and its Jacobians (cheap enough for two
    rows that they are always computed).

    Returns:
        (residual (2,), Jacobian in o_r (2, 6), in c (2, 3), ok).
    """
    contact = world_p_contact.reshape(1, 3)
    env_value = np.empty(1)
    env_gradient = np.empty((1, 3))
    mesh_signed_distance(vertices_m, faces, feature_normals, on_surface_m, contact, env_value,
                         env_gradient)  # fmt: skip
    object_p = _inverse_apply(rest_T, _inverse_apply(world_T_hand, contact))
    obj_value = np.empty(1)
    obj_gradient = np.empty((1, 3))
    on_grid = np.empty(1, dtype=np.bool_)
    inside = trilinear(flat_values, strides, last_cell, last_node, origin_m, inv_voxel,
                       object_p, obj_value, obj_gradient, on_grid)  # fmt: skip
    residual = np.array([env_value[0], obj_value[0]])
    if inside < 1:
        return residual, np.zeros((2, 6)), np.zeros((2, 3)), False
    jac_rest, jac_contact = _h3_jacobians(
        env_gradient[0], obj_gradient[0], object_p[0], world_T_hand, rest_T
    )
    return residual, jac_rest, jac_contact, True


@numba.njit(cache=True)
def stack_contact_step(r2, j2, r3, j3_rest, j3_contact, r4, j4_contact, j4_force, with_jacobian):
    """One contact step's residuals stacked [h2 (N); h3 (2); h4 (6)] and their Jacobians in
    o_r (N + 8, 6), c (N + 8, 3) and f (N + 8, 3), zero where a factor does not see the
    variable (or (0, k) arrays without ``with_jacobian``).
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


@numba.njit(cache=True)
def contact_step(
    rest_T, world_p_contact, world_f_contact, world_T_hand, world_T_gripper, grasp_wrench,
    object_p_samples, first_faces, vertices_m, faces, feature_normals, on_surface_m,
    flat_values, strides, last_cell, last_node, origin_m, inv_voxel, with_jacobian,
):  # fmt: skip
    """h2, h3 and h4 of one contact step, stacked as :func:`stack_contact_step` does.

    Returns:
        (residual (N + 8,), Jacobians in o_r, c and f, ok).
    """
    r2, j2 = non_penetration(rest_T, world_T_hand, object_p_samples, first_faces, vertices_m,
                             faces, feature_normals, on_surface_m, with_jacobian)  # fmt: skip
    r3, j3_rest, j3_contact, ok = contact_kinematics(
        rest_T, world_p_contact, world_T_hand, vertices_m, faces, feature_normals, on_surface_m,
        flat_values, strides, last_cell, last_node, origin_m, inv_voxel,
    )  # fmt: skip
    r4, j4_contact, j4_force = _force_balance(
        world_T_gripper, world_p_contact, world_f_contact, grasp_wrench
    )
    residual, jac_rest, jac_contact, jac_force = stack_contact_step(
        r2, j2, r3, j3_rest, j3_contact, r4, j4_contact, j4_force, with_jacobian
    )
    return residual, jac_rest, jac_contact, jac_force, ok
