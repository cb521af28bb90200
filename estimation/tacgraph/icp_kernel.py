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

from estimation import compiled
from estimation.geometry.sdf_kernels import GridArrays, _clamp, trilinear_at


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
    # The grid's scalars as locals: read from their arrays at every point, they cost a third.
    o0, o1, o2 = origin_m[0], origin_m[1], origin_m[2]
    l0, l1, l2 = last_node[0], last_node[1], last_node[2]
    count = points_m.shape[0]
    for b in range(poses.shape[0]):
        pose = poses[b]
        r00, r01, r02, t0 = pose[0, 0], pose[0, 1], pose[0, 2], pose[0, 3]
        r10, r11, r12, t1 = pose[1, 0], pose[1, 1], pose[1, 2], pose[1, 3]
        r20, r21, r22, t2 = pose[2, 0], pose[2, 1], pose[2, 2], pose[2, 3]
        total = 0.0
        # The gradient and the upper triangle of the Gauss-Newton matrix, as locals (held in
        # registers, where the arrays' elements were loaded and stored at every point).
        e0 = e1 = e2 = e3 = e4 = e5 = 0.0
        h00 = h01 = h02 = h03 = h04 = h05 = h11 = h12 = h13 = h14 = h15 = 0.0
        h22 = h23 = h24 = h25 = h33 = h34 = h35 = h44 = h45 = h55 = 0.0
        for n in range(count):
            dx = points_m[n, 0] - t0
            dy = points_m[n, 1] - t1
            dz = points_m[n, 2] - t2
            qx = dx * r00 + dy * r10 + dz * r20
            qy = dx * r01 + dy * r11 + dz * r21
            qz = dx * r02 + dy * r12 + dz * r22
            gx, bx = _clamp((qx - o0) * inv_voxel, l0, voxel_m)
            gy, by = _clamp((qy - o1) * inv_voxel, l1, voxel_m)
            gz, bz = _clamp((qz - o2) * inv_voxel, l2, voxel_m)
            residual, g0, g1, g2 = trilinear_at(grid, gx, gy, gz)
            distance = math.sqrt(bx * bx + by * by + bz * bz)
            if distance > 0.0:
                residual += distance
                if bx != 0.0:
                    g0 = bx / distance
                if by != 0.0:
                    g1 = by / distance
                if bz != 0.0:
                    g2 = bz / distance
            scale = 1.0
            magnitude = abs(residual)
            if huber_m > 0.0 and magnitude > huber_m:
                robust = math.sqrt(2.0 * huber_m * magnitude - huber_m * huber_m)
                scale = huber_m / robust
                residual = math.copysign(robust, residual)
            total += residual * residual
            if not with_jacobian:
                continue
            j0 = (g1 * qz - g2 * qy) * scale
            j1 = (g2 * qx - g0 * qz) * scale
            j2 = (g0 * qy - g1 * qx) * scale
            j3, j4, j5 = -g0 * scale, -g1 * scale, -g2 * scale
            e0 += j0 * residual
            e1 += j1 * residual
            e2 += j2 * residual
            e3 += j3 * residual
            e4 += j4 * residual
            e5 += j5 * residual
            h00 += j0 * j0
            h01 += j0 * j1
            h02 += j0 * j2
            h03 += j0 * j3
            h04 += j0 * j4
            h05 += j0 * j5
            h11 += j1 * j1
            h12 += j1 * j2
            h13 += j1 * j3
            h14 += j1 * j4
            h15 += j1 * j5
            h22 += j2 * j2
            h23 += j2 * j3
            h24 += j2 * j4
            h25 += j2 * j5
            h33 += j3 * j3
            h34 += j3 * j4
            h35 += j3 * j5
            h44 += j4 * j4
            h45 += j4 * j5
            h55 += j5 * j5
        cost[b] = total / count
        if with_jacobian:
            gradient[b, 0], gradient[b, 1], gradient[b, 2] = e0, e1, e2
            gradient[b, 3], gradient[b, 4], gradient[b, 5] = e3, e4, e5
            upper = (
                h00, h01, h02, h03, h04, h05, h11, h12, h13, h14, h15,
                h22, h23, h24, h25, h33, h34, h35, h44, h45, h55,
            )  # fmt: skip
            k = 0
            for i in range(6):
                for j in range(i, 6):
                    hessian[b, i, j] = upper[k]
                    hessian[b, j, i] = upper[k]
                    k += 1
