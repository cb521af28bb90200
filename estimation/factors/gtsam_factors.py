"""TacGraph's factors h1-h4 as GTSAM ``CustomFactor`` objects.

Each ``*_factor`` function binds a factor's measurements (with :func:`functools.partial`) into
a GTSAM error callback ``error(this, values, H)``, which fills the Jacobians only when ``H`` is
not None. With the SDFs TacGraph uses by default (the object's grid,
:class:`~estimation.geometry.sdf.SignedDistanceField`; the environment's exact brute force,
:class:`~estimation.geometry.sdf.ExactSignedDistance`) the callback evaluates its factor in one
compiled call (:mod:`estimation.factors.kernels`); with any other SDF, or where a kernel
reports that it cannot (a point off the object's grid), it calls the reference error
functions of :mod:`estimation.factors.residuals`.

Sigmas whiten the residuals: m for h1-h3, N and N·m for h4's force and torque rows.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import gtsam
import numpy as np

from estimation.factors import kernels
from estimation.factors.residuals import (
    contact_kinematics_error_from_hand,
    geometric_consistency_error,
    huber_residual,
    non_penetration_error_from_hand,
)
from estimation.geometry.sdf import ExactSignedDistance, SignedDistanceField
from estimation.geometry.sdf_kernels import mesh_closest_faces


def geometric_consistency_factor(
    rest_key: int,
    gripper_p_points: np.ndarray,
    object_sdf: Any,
    sigma_m: float,
    huber_k: float = 0.0,
) -> gtsam.CustomFactor:
    """h1 on o_r, with an optional per-point Huber loss.

    GTSAM's robust noise models reweight a factor's whole stacked error, so the per-point
    loss is applied in the residual instead (:func:`~estimation.factors.residuals.huber_residual`).

    Args:
        rest_key: o_r's key.
        gripper_p_points: (N, 3) observed points, gripper frame, m.
        object_sdf: The object's SDF (object frame).
        sigma_m: Each point's sigma, m.
        huber_k: Huber threshold in sigmas; 0 for a plain Gaussian.
    """
    noise = gtsam.noiseModel.Isotropic.Sigma(len(gripper_p_points), sigma_m)
    points = np.ascontiguousarray(gripper_p_points, dtype=float)
    error = partial(_h1, points, object_sdf, huber_k * sigma_m)
    grid = _grid(object_sdf)
    if grid is not None:
        error = partial(
            _h1_compiled, kernels.geometric_consistency, points, grid, huber_k * sigma_m, error
        )
    return gtsam.CustomFactor(noise, [rest_key], error)


def non_penetration_factor(
    rest_key: int,
    world_T_gripper: np.ndarray,
    in_hand_T: np.ndarray,
    object_p_samples: np.ndarray,
    environment_sdf: Any,
    sigma_m: float,
    rest_T_guess: np.ndarray | None = None,
) -> gtsam.CustomFactor:
    """h2 on o_r.

    Args:
        rest_key: o_r's key.
        world_T_gripper: (4, 4) g_t.
        in_hand_T: (4, 4) δ_t, gripper frame.
        object_p_samples: (N, 3) object samples, object frame, m.
        environment_sdf: The environment's SDF (world frame).
        sigma_m: Each sample's sigma, m.
        rest_T_guess: (4, 4) the rest pose near which the factor will be evaluated (the
            step's initial estimate), or None. With the environment's compiled brute force,
            each sample's search then starts at the face closest to it there, which makes
            most other faces quick to rule out: a speed hint, the residuals are the same.
    """
    noise = gtsam.noiseModel.Isotropic.Sigma(len(object_p_samples), sigma_m)
    world_T_hand = np.asarray(world_T_gripper, float) @ np.asarray(in_hand_T, float)
    samples = np.ascontiguousarray(object_p_samples, dtype=float)
    mesh = _mesh(environment_sdf, len(samples))
    if mesh is None:
        error = partial(_h2, world_T_hand, samples, environment_sdf)
        return gtsam.CustomFactor(noise, [rest_key], error)
    first_faces = _first_faces(mesh, world_T_hand, samples, rest_T_guess)
    error = partial(_h2_compiled, kernels.non_penetration, world_T_hand, samples, first_faces, mesh)
    return gtsam.CustomFactor(noise, [rest_key], error)


def contact_kinematics_factor(
    rest_key: int,
    contact_key: int,
    world_T_gripper: np.ndarray,
    in_hand_T: np.ndarray,
    environment_sdf: Any,
    object_sdf: Any,
    sigma_m: float,
) -> gtsam.CustomFactor:
    """h3 on (o_r, c_t).

    Args:
        rest_key: o_r's key.
        contact_key: c_t's key.
        world_T_gripper: (4, 4) g_t.
        in_hand_T: (4, 4) δ_t, gripper frame.
        environment_sdf: The environment's SDF (world frame).
        object_sdf: The object's SDF (object frame).
        sigma_m: Both rows' sigma, m.
    """
    noise = gtsam.noiseModel.Isotropic.Sigma(2, sigma_m)
    world_T_hand = np.asarray(world_T_gripper, float) @ np.asarray(in_hand_T, float)
    error = partial(_h3, world_T_hand, environment_sdf, object_sdf)
    mesh, grid = _mesh(environment_sdf, 1), _grid(object_sdf)
    if mesh is not None and grid is not None:
        error = partial(_h3_compiled, kernels.contact_kinematics, world_T_hand, mesh, grid, error)
    return gtsam.CustomFactor(noise, [rest_key, contact_key], error)


def force_balance_factor(
    contact_key: int,
    force_key: int,
    world_T_gripper: np.ndarray,
    grasp_wrench: np.ndarray,
    sigma_n: float,
    sigma_nm: float,
) -> gtsam.CustomFactor:
    """h4 on (c_t, f_t).

    Args:
        contact_key: c_t's key.
        force_key: f_t's key.
        world_T_gripper: (4, 4) g_t.
        grasp_wrench: (6,) w_t, gripper frame (N, then N·m).
        sigma_n: The force rows' sigma, N.
        sigma_nm: The torque rows' sigma, N·m.
    """
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_n] * 3 + [sigma_nm] * 3))
    error = partial(
        _h4,
        np.ascontiguousarray(world_T_gripper, dtype=float),
        np.ascontiguousarray(grasp_wrench, dtype=float),
    )
    return gtsam.CustomFactor(noise, [contact_key, force_key], error)


def contact_step_factor(
    rest_key: int,
    contact_key: int,
    force_key: int,
    world_T_gripper: np.ndarray,
    in_hand_T: np.ndarray,
    object_p_samples: np.ndarray,
    environment_sdf: Any,
    object_sdf: Any,
    grasp_wrench: np.ndarray,
    sigmas: tuple[float, float, float, float],
    rest_T_guess: np.ndarray | None = None,
) -> gtsam.CustomFactor:
    """h2, h3 and h4 of one contact step as one CustomFactor on (o_r, c_t, f_t).

    The residuals are the three factors' own, stacked [h2 (N rows); h3 (2); h4 (6)], each
    row with its factor's sigma, so the error is the sum of theirs and the Gaussian the same.
    One factor, not three, because every CustomFactor evaluation pays GTSAM's Python round
    trip, which costs about as much as h3's and h4's arithmetic, and iSAM2 and LM evaluate a
    step's factors together, a dozen times per particle and step.

    Args:
        rest_key: o_r's key.
        contact_key: c_t's key.
        force_key: f_t's key.
        world_T_gripper: (4, 4) g_t.
        in_hand_T: (4, 4) δ_t, gripper frame.
        object_p_samples: (N, 3) h2's object samples near the environment, object frame, m
            (N may be 0).
        environment_sdf: The environment's SDF (world frame).
        object_sdf: The object's SDF (object frame).
        grasp_wrench: (6,) w_t, gripper frame (N, then N·m).
        sigmas: (h2's m, h3's m, h4's force rows N, h4's torque rows N·m).
        rest_T_guess: As :func:`non_penetration_factor`'s.

    Raises:
        ValueError: If ``sigmas`` are not four positive numbers.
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
            _contact_step_compiled, kernels.contact_step, world_T_hand, world_T_gripper,
            wrench, samples, first_faces, mesh, grid, error,
        )  # fmt: skip
    return gtsam.CustomFactor(noise, keys, error)


# ----------------------------------------------------------------------------- choosing the path
# The kernels get an SDF's arrays as the plain tuple of their GridArrays or MeshArrays fields,
# which numba dispatches faster (see estimation.geometry.sdf_kernels).
def _grid(sdf: Any) -> tuple | None:
    """The object SDF's grid for the compiled kernels, or None for an SDF they do not know."""
    return tuple(sdf.kernel_arrays()) if type(sdf) is SignedDistanceField else None


def _mesh(sdf: Any, point_count: int) -> tuple | None:
    """The environment SDF's mesh for brute force on ``point_count`` points, or None."""
    if type(sdf) is not ExactSignedDistance:
        return None
    mesh = sdf.kernel_arrays(point_count)
    return None if mesh is None else tuple(mesh)


def _first_faces(
    mesh: tuple, world_T_hand: np.ndarray, samples: np.ndarray, rest_T_guess: np.ndarray | None
) -> np.ndarray:
    """Where the compiled brute force starts each sample's search: (N,) int64.

    The face closest to the sample with o_r at ``rest_T_guess``; face 0 without a guess.
    """
    if rest_T_guess is None:
        return np.zeros(len(samples), dtype=np.int64)
    world_T_object = world_T_hand @ np.asarray(rest_T_guess, float)
    world_p = samples @ world_T_object[:3, :3].T + world_T_object[:3, 3]
    return mesh_closest_faces(mesh, np.ascontiguousarray(world_p))


# ----------------------------------------------------------------------------- error callbacks
def _pose(values: gtsam.Values, key: int) -> np.ndarray:
    return values.atPose3(key).matrix()


def _h1(points, sdf, huber_m, this, values, H):
    residual, jac = geometric_consistency_error(
        _pose(values, this.keys()[0]), points, sdf, H is not None
    )
    residual, jac = huber_residual(residual, jac, huber_m)
    if H is not None:
        H[0] = jac
    return residual


def _h2(world_T_hand, samples, sdf, this, values, H):
    residual, jac = non_penetration_error_from_hand(
        _pose(values, this.keys()[0]), world_T_hand, samples, sdf, H is not None
    )
    if H is not None:
        H[0] = jac
    return residual


def _h3(world_T_hand, env_sdf, obj_sdf, this, values, H):
    keys = this.keys()
    residual, jac_rest, jac_contact = contact_kinematics_error_from_hand(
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
    residual, jac_contact, jac_force = kernels.force_balance(
        world_T_gripper, values.atPoint3(keys[0]), values.atPoint3(keys[1]), wrench
    )
    if H is not None:
        H[0], H[1] = jac_contact, jac_force
    return residual


def _h1_compiled(kernel, points, grid, huber_m, reference, this, values, H):
    residual, jac, ok = kernel(_pose(values, this.keys()[0]), points, grid, huber_m, H is not None)
    if not ok:  # a point off the grid: the reference path's exact fallback
        return reference(this, values, H)
    if H is not None:
        H[0] = jac
    return residual


def _h2_compiled(kernel, world_T_hand, samples, first_faces, mesh, this, values, H):
    residual, jac = kernel(
        _pose(values, this.keys()[0]), world_T_hand, samples, first_faces, mesh, H is not None
    )
    if H is not None:
        H[0] = jac
    return residual


def _h3_compiled(kernel, world_T_hand, mesh, grid, reference, this, values, H):
    keys = this.keys()
    residual, jac_rest, jac_contact, ok = kernel(
        _pose(values, keys[0]), values.atPoint3(keys[1]), world_T_hand, mesh, grid
    )
    if not ok:  # the contact off the object's grid
        return reference(this, values, H)
    if H is not None:
        H[0], H[1] = jac_rest, jac_contact
    return residual


def _contact_step(
    world_T_hand, world_T_gripper, wrench, samples, env_sdf, obj_sdf, this, values, H
):
    keys = this.keys()
    rest_T, want = _pose(values, keys[0]), H is not None
    contact, force = values.atPoint3(keys[1]), values.atPoint3(keys[2])
    r2, j2 = non_penetration_error_from_hand(rest_T, world_T_hand, samples, env_sdf, want)
    r3, j3_rest, j3_contact = contact_kinematics_error_from_hand(
        rest_T, contact, world_T_hand, env_sdf, obj_sdf, want
    )
    r4, j4_contact, j4_force = kernels.force_balance(world_T_gripper, contact, force, wrench)
    if not want:
        j2, j3_rest, j3_contact = np.zeros((0, 6)), np.zeros((2, 6)), np.zeros((2, 3))
    residual, *jacobians = kernels.stack_contact_step(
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
        world_T_hand, world_T_gripper, wrench, samples, first_faces, mesh, grid,
        H is not None,
    )  # fmt: skip
    if not ok:  # the contact off the object's grid
        return reference(this, values, H)
    if H is not None:
        H[0], H[1], H[2] = jac_rest, jac_contact, jac_force
    return residual
