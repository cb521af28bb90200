"""The ICP of many rest-pose candidates at once, compiled: cost and normal equations per pose.

:func:`~estimation.tacgraph.particles.icp_refine_many` refines hundreds of candidate poses
against one point cloud at every reset. Written with numpy, each step builds (C, N, 6)
Jacobians, scales copies of them by the Huber weights and multiplies them out; this kernel
walks the candidates and points once and accumulates each pose's 6 x 6 Gauss-Newton matrix
and gradient directly, with the same arithmetic (the object SDF's bounded trilinear lookup,
:func:`~estimation.factors.kernels.geometric_consistency_jacobian`'s rows and
:func:`~estimation.factors.kernels.huber`'s scaling), so the results agree with the numpy
path to rounding.
"""

from __future__ import annotations

import math

import numpy as np

from estimation import compiled
from estimation.geometry.sdf_kernels import GridArrays, _clamp, _interpolate


@compiled.njit
def icp_normal_equations(grid, poses, points_m, huber_m, with_jacobian, cost, hessian, gradient):
    """Each pose's mean robust squared residual, and its Gauss-Newton system.

    The residual of point p under rest pose (R, t) is the object SDF at q = Rᵀ (p - t) (the
    grid's trilinear value, bounded off the grid as
    :func:`~estimation.geometry.sdf_kernels.trilinear_bounded`), Huber-robustified as
    :func:`~estimation.factors.kernels.huber` (``huber_m`` <= 0: plain).

    Args:
        grid: The object SDF's grid (:class:`~estimation.geometry.sdf_kernels.GridArrays`
            fields, as a plain tuple).
        poses: (B, 4, 4) rest poses o_r (gripper_T_object).
        points_m: (N, 3) observed points, gripper frame, m.
        huber_m: The Huber threshold, m.
        with_jacobian: Also accumulate the systems.
        cost: (B,) written: mean robust squared residual, m².
        hessian: (B, 6, 6) written where ``with_jacobian``: Σ Jᵀ J of the robust residuals.
        gradient: (B, 6) written where ``with_jacobian``: Σ Jᵀ r.
    """
    grid = GridArrays(*grid)
    origin_m, last_node, inv_voxel = grid.origin_m, grid.last_node, grid.inv_voxel
    voxel_m = 1.0 / inv_voxel
    count = points_m.shape[0]
    value = np.empty(1)
    sdf_gradient = np.empty((1, 3))
    jac = np.empty(6)
    for b in range(poses.shape[0]):
        pose = poses[b]
        total = 0.0
        if with_jacobian:
            for i in range(6):
                gradient[b, i] = 0.0
                for j in range(6):
                    hessian[b, i, j] = 0.0
        for n in range(count):
            dx = points_m[n, 0] - pose[0, 3]
            dy = points_m[n, 1] - pose[1, 3]
            dz = points_m[n, 2] - pose[2, 3]
            qx = dx * pose[0, 0] + dy * pose[1, 0] + dz * pose[2, 0]
            qy = dx * pose[0, 1] + dy * pose[1, 1] + dz * pose[2, 1]
            qz = dx * pose[0, 2] + dy * pose[1, 2] + dz * pose[2, 2]
            gx, bx = _clamp((qx - origin_m[0]) * inv_voxel, last_node[0], voxel_m)
            gy, by = _clamp((qy - origin_m[1]) * inv_voxel, last_node[1], voxel_m)
            gz, bz = _clamp((qz - origin_m[2]) * inv_voxel, last_node[2], voxel_m)
            _interpolate(grid, gx, gy, gz, 0, value, sdf_gradient, with_jacobian)
            residual = value[0]
            distance = math.sqrt(bx * bx + by * by + bz * bz)
            if distance > 0.0:
                residual += distance
                if with_jacobian:
                    if bx != 0.0:
                        sdf_gradient[0, 0] = bx / distance
                    if by != 0.0:
                        sdf_gradient[0, 1] = by / distance
                    if bz != 0.0:
                        sdf_gradient[0, 2] = bz / distance
            scale = 1.0
            magnitude = abs(residual)
            if huber_m > 0.0 and magnitude > huber_m:
                robust = math.sqrt(2.0 * huber_m * magnitude - huber_m * huber_m)
                scale = huber_m / robust
                residual = math.copysign(robust, residual)
            total += residual * residual
            if not with_jacobian:
                continue
            g0, g1, g2 = sdf_gradient[0, 0], sdf_gradient[0, 1], sdf_gradient[0, 2]
            jac[0] = (g1 * qz - g2 * qy) * scale
            jac[1] = (g2 * qx - g0 * qz) * scale
            jac[2] = (g0 * qy - g1 * qx) * scale
            jac[3], jac[4], jac[5] = -g0 * scale, -g1 * scale, -g2 * scale
            for i in range(6):
                gradient[b, i] += jac[i] * residual
                for j in range(i, 6):
                    hessian[b, i, j] += jac[i] * jac[j]
        cost[b] = total / count
        if with_jacobian:
            for i in range(6):
                for j in range(i):
                    hessian[b, i, j] = hessian[b, j, i]
