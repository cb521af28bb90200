"""TacGraph's factors (paper section IV-C), as pure error functions with analytic Jacobians.

Each error function returns the stacked residuals of one point set and, when asked, their
Jacobians; a few lines of GTSAM glue (``*_factor``) wrap each one in a ``gtsam.CustomFactor``.

Tangent conventions (GTSAM's): a Pose3 ``T`` is perturbed on the right, ``T ⊕ ξ = T·Exp(ξ)``
with ``ξ = (ω, v)``, rotation first; a Point3 ``p ⊕ d = p + d``. Under ``o_r ⊕ ξ`` a point ``q``
seen in the object frame moves as ``q - ω × q - v`` and a point ``P`` fixed on the object moves
in the outer frame as ``R (P + ω × P + v)``; the Jacobians below follow from these.

h3 and h4 see three-vectors, where numpy's per-call overhead was most of their cost (and they
are linearised a dozen times per particle and step): their arithmetic is in small compiled
(numba) functions, ``_h3_jacobians`` and ``_force_balance``, written out like the numpy.
With the SDFs TacGraph uses (the object's grid, the environment's exact brute force), the
GTSAM glue evaluates h1-h3 each in one compiled call (:mod:`estimation.factors.kernels`), and
these functions are the reference it is tested against and the path for any other SDF.

Variables: the rest pose ``o_r`` (gripper_T_object_rest), and per contact step the contact point
``c_t`` (world, m) and force ``f_t`` (world, N, on the object). Observations: the gripper pose
``g_t``, in-hand displacement ``δ_t`` and grasp wrench ``w_t``.
"""

from __future__ import annotations

import math
from functools import partial

import gtsam
import numba
import numpy as np

from estimation.geometry.sdf import ExactSignedDistance, SignedDistanceField
from estimation.geometry.sdf_kernels import mesh_closest_faces


def _sdf(sdf, points_m: np.ndarray, with_gradient: bool):
    """(value, gradient or None) of ``sdf`` at points the factor computed itself: through the
    SDF's unchecked entry point where it has one (``estimation.geometry.sdf``'s do), else its checked
    ``value`` / ``value_and_gradient``.
    """
    trusted = getattr(sdf, "evaluate_trusted", None)
    if trusted is not None:
        return trusted(np.ascontiguousarray(points_m, dtype=np.float64), with_gradient)
    if with_gradient:
        return sdf.value_and_gradient(points_m)
    return sdf.value(points_m), None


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
        return _sdf(object_sdf, object_p, False)[0], None
    value, gradient = _sdf(object_sdf, object_p, True)
    return value, geometric_consistency_jacobian(gradient, object_p)


@numba.njit(cache=True)
def geometric_consistency_jacobian(gradient, object_p):
    """δq = q × ω - v, so dS/dω = g × q and dS/dv = -g; (N, 6)."""
    jac = np.empty((len(object_p), 6))
    for n in range(len(object_p)):
        g, q = gradient[n], object_p[n]
        jac[n, 0] = g[1] * q[2] - g[2] * q[1]
        jac[n, 1] = g[2] * q[0] - g[0] * q[2]
        jac[n, 2] = g[0] * q[1] - g[1] * q[0]
        jac[n, 3], jac[n, 4], jac[n, 5] = -g[0], -g[1], -g[2]
    return jac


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
    return _non_penetration(
        rest_T, world_T_gripper @ in_hand_T, object_p_samples, environment_sdf, jacobian
    )


def _non_penetration(rest_T, world_T_hand, object_p_samples, environment_sdf, jac):
    """h2 with g δ = ``world_T_hand`` given (fixed per factor, so formed once)."""
    world_T_object = world_T_hand @ rest_T
    rotation = world_T_object[:3, :3]
    world_p = object_p_samples @ rotation.T + world_T_object[:3, 3]
    if not jac:
        return np.minimum(0.0, _sdf(environment_sdf, world_p, False)[0]), None
    value, gradient = _sdf(environment_sdf, world_p, True)
    return _h2_residual_and_jacobian(
        value, gradient, np.ascontiguousarray(rotation), object_p_samples
    )


@numba.njit(cache=True)
def _h2_residual_and_jacobian(value, gradient, rotation, object_p):
    """min(0, S) and its (N, 6) Jacobian, zero where S >= 0: δx = R (ω × P + v), so
    dS/dω = P × (Rᵀ g) and dS/dv = Rᵀ g.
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
    world_T_hand = world_T_gripper @ in_hand_T
    return _contact_kinematics(
        rest_T, world_p_contact, world_T_hand, environment_sdf, object_sdf, jacobian
    )


def _contact_kinematics(rest_T, world_p_contact, world_T_hand, environment_sdf, object_sdf, jac):
    """h3 with g δ = ``world_T_hand`` given (fixed per factor, so formed once)."""
    contact = np.asarray(world_p_contact, float).reshape(1, 3)
    env_value, env_gradient = _sdf(environment_sdf, contact, True)
    # y = (g δ)⁻¹ c in the gripper frame; q = o_r⁻¹ y in the object frame.
    hand_p = (contact - world_T_hand[:3, 3]) @ world_T_hand[:3, :3]
    object_p = (hand_p - rest_T[:3, 3]) @ rest_T[:3, :3]
    obj_value, obj_gradient = _sdf(object_sdf, object_p, True)
    residual = np.array([env_value[0], obj_value[0]])
    if not jac:
        return residual, None, None
    jac_rest, jac_contact = _h3_jacobians(
        env_gradient[0], obj_gradient[0], object_p[0], world_T_hand, rest_T
    )
    return residual, jac_rest, jac_contact


@numba.njit(cache=True)
def _h3_jacobians(env_gradient, obj_gradient, object_p, world_T_hand, rest_T):
    """h3's Jacobians: row 0 (SDF_env(c)) depends on c alone, with gradient g_env; row 1
    (SDF_obj(q)) moves as δq = q × ω - v under o_r and as (g δ o_r)ᵀ dc under c.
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
    residual, jac_contact, jac_force = _force_balance(
        np.ascontiguousarray(world_T_gripper, dtype=float),
        np.asarray(world_p_contact, float),
        np.asarray(world_f_contact, float),
        np.ascontiguousarray(grasp_wrench, dtype=float),
    )
    if not jacobian:
        return residual, None, None
    return residual, jac_contact, jac_force


@numba.njit(cache=True)
def _force_balance(world_T_gripper, world_p_contact, world_f_contact, grasp_wrench):
    """h4 and its Jacobians. With R = g's rotation, F = Rᵀ f and lever ℓ = Rᵀ (c - g's
    origin): residual [F; ℓ × F] - w; d/dc = [0; -[F]ₓ Rᵀ], d/df = [Rᵀ; [ℓ]ₓ Rᵀ].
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


# ----------------------------------------------------------------------------- GTSAM glue
def _pose(values, key) -> np.ndarray:
    return values.atPose3(key).matrix()


def huber_residual(residual: np.ndarray, jacobian: np.ndarray | None, threshold: float):
    """Per-element Huber loss as a least-squares residual: r' = sign(r) sqrt(2 ρ(r)), where
    ρ(r) = r²/2 inside the threshold and threshold (|r| - threshold/2) outside, so that
    Σ r'²/2 is the Huber cost; the Jacobian is scaled by dr'/dr = threshold / |r'| outside.
    """
    if threshold <= 0:
        return residual, jacobian
    if jacobian is None:
        return _huber(residual, np.zeros((len(residual), 0)), threshold)[0], None
    return _huber(residual, jacobian, threshold)


@numba.njit(cache=True)
def _huber(residual, jacobian, threshold):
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


def _h1(points, sdf, huber_m, this, values, H):
    residual, jac = geometric_consistency_error(
        _pose(values, this.keys()[0]), points, sdf, H is not None
    )
    residual, jac = huber_residual(residual, jac, huber_m)
    if H is not None:
        H[0] = jac
    return residual


def _h2(world_T_hand, samples, sdf, this, values, H):
    residual, jac = _non_penetration(
        _pose(values, this.keys()[0]), world_T_hand, samples, sdf, H is not None
    )
    if H is not None:
        H[0] = jac
    return residual


def _h3(world_T_hand, env_sdf, obj_sdf, this, values, H):
    keys = this.keys()
    residual, jac_rest, jac_contact = _contact_kinematics(
        _pose(values, keys[0]), values.atPoint3(keys[1]), world_T_hand, env_sdf, obj_sdf,
        H is not None,
    )  # fmt: skip
    if H is not None:
        H[0], H[1] = jac_rest, jac_contact
    return residual


def _h4(world_T_gripper, wrench, this, values, H):
    keys = this.keys()
    # The pose and the wrench are contiguous float64 already (the factor made them so), so
    # the compiled core takes them as they are.
    residual, jac_contact, jac_force = _force_balance(
        world_T_gripper, values.atPoint3(keys[0]), values.atPoint3(keys[1]), wrench
    )
    if H is not None:
        H[0], H[1] = jac_contact, jac_force
    return residual


def _h1_compiled(kernel, points, grid, huber_m, reference, this, values, H):
    residual, jac, ok = kernel(_pose(values, this.keys()[0]), points, *grid, huber_m, H is not None)
    if not ok:  # a point off the grid: the reference path's exact fallback
        return reference(this, values, H)
    if H is not None:
        H[0] = jac
    return residual


def _h2_compiled(kernel, world_T_hand, samples, first_faces, mesh, this, values, H):
    residual, jac = kernel(
        _pose(values, this.keys()[0]), world_T_hand, samples, first_faces, *mesh, H is not None
    )
    if H is not None:
        H[0] = jac
    return residual


def _h3_compiled(kernel, world_T_hand, mesh, grid, reference, this, values, H):
    keys = this.keys()
    residual, jac_rest, jac_contact, ok = kernel(
        _pose(values, keys[0]), values.atPoint3(keys[1]), world_T_hand, *mesh, *grid
    )
    if not ok:  # the contact off the object's grid
        return reference(this, values, H)
    if H is not None:
        H[0], H[1] = jac_rest, jac_contact
    return residual


def _kernels():
    """:mod:`estimation.factors.kernels`, imported where a factor is made (it builds on this
    module's kernels) and bound into the factor, so a call pays no import.
    """
    from estimation.factors import kernels as factor_kernels

    return factor_kernels


def _grid(sdf) -> tuple | None:
    """The object SDF's arrays for :mod:`estimation.factors.kernels`, or None (any other SDF
    takes the reference path).
    """
    return sdf.kernel_arrays() if type(sdf) is SignedDistanceField else None


def _mesh(sdf, point_count: int) -> tuple | None:
    """The environment SDF's arrays for brute force on ``point_count`` points, or None."""
    return sdf.kernel_arrays(point_count) if type(sdf) is ExactSignedDistance else None


def geometric_consistency_factor(
    rest_key, gripper_p_points, object_sdf, sigma_m: float, huber_k: float = 0.0
):
    """h1 as a CustomFactor; ``huber_k`` > 0 makes each point's loss Huber (threshold in
    sigmas). GTSAM's robust noise models reweight a factor's whole stacked error, so the
    per-point kernel is applied in the residual instead (see :func:`huber_residual`).
    """
    noise = gtsam.noiseModel.Isotropic.Sigma(len(gripper_p_points), sigma_m)
    points = np.ascontiguousarray(gripper_p_points, dtype=float)
    error = partial(_h1, points, object_sdf, huber_k * sigma_m)
    grid = _grid(object_sdf)
    if grid is not None:
        error = partial(
            _h1_compiled, _kernels().geometric_consistency, points, grid, huber_k * sigma_m, error
        )
    return gtsam.CustomFactor(noise, [rest_key], error)


def _first_faces(mesh, world_T_hand, samples, rest_T_guess) -> np.ndarray:
    """Each sample's closest environment face with o_r at ``rest_T_guess`` (None: face 0),
    where the compiled brute force starts its search.
    """
    if rest_T_guess is None:
        return np.zeros(len(samples), dtype=np.int64)
    world_T_object = world_T_hand @ np.asarray(rest_T_guess, float)
    world_p = samples @ world_T_object[:3, :3].T + world_T_object[:3, 3]
    return mesh_closest_faces(*mesh[:3], np.ascontiguousarray(world_p))


def non_penetration_factor(
    rest_key,
    world_T_gripper,
    in_hand_T,
    object_p_samples,
    environment_sdf,
    sigma_m: float,
    rest_T_guess: np.ndarray | None = None,
):
    """h2 as a CustomFactor. ``rest_T_guess``: the rest pose near which it will be evaluated
    (the step's initial estimate); with the environment's compiled brute force, each
    sample's search then starts at the face closest to it there, which makes most other
    faces quick to rule out (a speed hint: the residuals are the same).
    """
    noise = gtsam.noiseModel.Isotropic.Sigma(len(object_p_samples), sigma_m)
    world_T_hand = np.asarray(world_T_gripper, float) @ np.asarray(in_hand_T, float)
    samples = np.ascontiguousarray(object_p_samples, dtype=float)
    mesh = _mesh(environment_sdf, len(samples))
    if mesh is None:
        error = partial(_h2, world_T_hand, samples, environment_sdf)
        return gtsam.CustomFactor(noise, [rest_key], error)
    first_faces = _first_faces(mesh, world_T_hand, samples, rest_T_guess)
    error = partial(
        _h2_compiled, _kernels().non_penetration, world_T_hand, samples, first_faces, mesh
    )
    return gtsam.CustomFactor(noise, [rest_key], error)


def contact_kinematics_factor(
    rest_key, contact_key, world_T_gripper, in_hand_T, environment_sdf, object_sdf, sigma_m: float
):
    noise = gtsam.noiseModel.Isotropic.Sigma(2, sigma_m)
    world_T_hand = np.asarray(world_T_gripper, float) @ np.asarray(in_hand_T, float)
    error = partial(_h3, world_T_hand, environment_sdf, object_sdf)
    mesh, grid = _mesh(environment_sdf, 1), _grid(object_sdf)
    if mesh is not None and grid is not None:
        error = partial(
            _h3_compiled, _kernels().contact_kinematics, world_T_hand, mesh, grid, error
        )
    return gtsam.CustomFactor(noise, [rest_key, contact_key], error)


def force_balance_factor(
    contact_key, force_key, world_T_gripper, grasp_wrench, sigma_n: float, sigma_nm: float
):
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_n] * 3 + [sigma_nm] * 3))
    error = partial(
        _h4,
        np.ascontiguousarray(world_T_gripper, dtype=float),
        np.ascontiguousarray(grasp_wrench, dtype=float),
    )
    return gtsam.CustomFactor(noise, [contact_key, force_key], error)


def _contact_step(
    world_T_hand, world_T_gripper, wrench, samples, env_sdf, obj_sdf, this, values, H
):
    keys = this.keys()
    rest_T, want = _pose(values, keys[0]), H is not None
    contact, force = values.atPoint3(keys[1]), values.atPoint3(keys[2])
    r2, j2 = _non_penetration(rest_T, world_T_hand, samples, env_sdf, want)
    r3, j3_rest, j3_contact = _contact_kinematics(
        rest_T, contact, world_T_hand, env_sdf, obj_sdf, want
    )
    r4, j4_contact, j4_force = _force_balance(world_T_gripper, contact, force, wrench)
    if not want:
        j2, j3_rest, j3_contact = np.zeros((0, 6)), np.zeros((2, 6)), np.zeros((2, 3))
    residual, *jacobians = _kernels().stack_contact_step(
        r2, j2, r3, j3_rest, j3_contact, r4, j4_contact, j4_force, want
    )
    if want:
        H[0], H[1], H[2] = jacobians
    return residual


def _contact_step_compiled(
    kernel, world_T_hand, world_T_gripper, wrench, samples, first_faces, mesh, grid, reference,
    this, values, H,
):  # fmt: skip
    keys = this.keys()
    residual, jac_rest, jac_contact, jac_force, ok = kernel(
        _pose(values, keys[0]), values.atPoint3(keys[1]), values.atPoint3(keys[2]),
        world_T_hand, world_T_gripper, wrench, samples, first_faces, *mesh, *grid,
        H is not None,
    )  # fmt: skip
    if not ok:  # the contact off the object's grid
        return reference(this, values, H)
    if H is not None:
        H[0], H[1], H[2] = jac_rest, jac_contact, jac_force
    return residual


def contact_step_factor(
    rest_key,
    contact_key,
    force_key,
    world_T_gripper,
    in_hand_T,
    object_p_samples,
    environment_sdf,
    object_sdf,
    grasp_wrench,
    sigmas: tuple[float, float, float, float],
    rest_T_guess: np.ndarray | None = None,
):
    """h2, h3 and h4 of one contact step as one CustomFactor on (o_r, c_t, f_t).

    The residuals are the three factors' own, stacked [h2 (N rows); h3 (2); h4 (6)], each
    row with its factor's sigma, so the error is the sum of theirs and the Gaussian the same.
    One factor, not three, because every CustomFactor evaluation pays GTSAM's Python round
    trip (about 8 us to linearise, 2 us to score: h3 and h4 cost little more than that) and
    iSAM2 and LM evaluate a step's factors together, a dozen times per particle and step.

    Args:
        rest_key, contact_key, force_key: o_r's, c_t's and f_t's keys.
        world_T_gripper, in_hand_T, grasp_wrench: The step's g_t, δ_t and w_t.
        object_p_samples: (N, 3) h2's object samples near the environment, object frame, m
            (N may be 0).
        environment_sdf, object_sdf: The SDFs (world and object frames).
        sigmas: (h2's m, h3's m, h4's force rows N, h4's torque rows N·m).
        rest_T_guess: As :func:`non_penetration_factor`'s.
    """
    if len(sigmas) != 4 or not all(np.isfinite(sigma) and sigma > 0 for sigma in sigmas):
        raise ValueError(
            f"sigmas must be four positive numbers (h2 m, h3 m, h4 N, h4 N·m), got {sigmas!r}"
        )
    penetration_m, contact_m, force_n, torque_nm = sigmas
    samples = np.ascontiguousarray(object_p_samples, dtype=float).reshape(-1, 3)
    noise = gtsam.noiseModel.Diagonal.Sigmas(
        np.concatenate(
            [np.full(len(samples), penetration_m), [contact_m] * 2, [force_n] * 3, [torque_nm] * 3]
        )
    )
    world_T_gripper = np.ascontiguousarray(world_T_gripper, dtype=float)
    world_T_hand = world_T_gripper @ np.asarray(in_hand_T, float)
    wrench = np.ascontiguousarray(grasp_wrench, dtype=float)
    keys = [rest_key, contact_key, force_key]
    error = partial(
        _contact_step, world_T_hand, world_T_gripper, wrench, samples, environment_sdf, object_sdf
    )
    mesh, grid = _mesh(environment_sdf, max(len(samples), 1)), _grid(object_sdf)
    if mesh is not None and grid is not None:
        first_faces = _first_faces(mesh, world_T_hand, samples, rest_T_guess)
        error = partial(
            _contact_step_compiled, _kernels().contact_step, world_T_hand, world_T_gripper,
            wrench, samples, first_faces, mesh, grid, error,
        )  # fmt: skip
    return gtsam.CustomFactor(noise, keys, error)
