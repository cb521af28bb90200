"""TacGraph's factors: residuals on hand-worked cases, Jacobians against numerical derivatives."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
import trimesh
from gtsam.utils.numerical_derivative import (
    numericalDerivative11,
    numericalDerivative21,
    numericalDerivative22,
    numericalDerivative31,
    numericalDerivative32,
    numericalDerivative33,
)

from estimation.factors.gtsam_factors import (
    contact_kinematics_factor,
    contact_step_factor,
    force_balance_factor,
    geometric_consistency_factor,
    non_penetration_factor,
)
from estimation.factors.residuals import (
    contact_kinematics_error,
    force_balance_error,
    geometric_consistency_error,
    huber_residual,
    non_penetration_error,
)
from estimation.geometry.se3 import make_pose, pose_from_rotvec


class SphereSdf:
    """|x - c| - r: an exact SDF with a smooth gradient away from the centre."""

    def __init__(self, radius_m=0.02, center_m=(0.0, 0.0, 0.0)):
        self.radius, self.center = radius_m, np.asarray(center_m)

    def value(self, points):
        return np.linalg.norm(points - self.center, axis=1) - self.radius

    def value_and_gradient(self, points):
        delta = points - self.center
        norm = np.linalg.norm(delta, axis=1)
        return norm - self.radius, delta / norm[:, None]


class PlaneSdf:
    """z - height: the floor."""

    def __init__(self, height_m=0.0):
        self.height = height_m

    def value(self, points):
        return points[:, 2] - self.height

    def value_and_gradient(self, points):
        gradient = np.zeros_like(points)
        gradient[:, 2] = 1.0
        return points[:, 2] - self.height, gradient


def _random_pose(rng, scale_m=0.02) -> np.ndarray:
    return pose_from_rotvec(rng.normal(0, 0.5, 3), rng.normal(0, scale_m, 3))


# ----------------------------------------------------------------------------- h1
def test_h1_residual_by_hand():
    # A point 5 mm outside a 20 mm sphere, rest pose shifting the object 1 mm along x.
    rest = make_pose(translation_m=[0.001, 0.0, 0.0])
    points = np.array([[0.026, 0.0, 0.0], [0.001, 0.0, 0.0]])
    residual, _ = geometric_consistency_error(rest, points, SphereSdf())
    np.testing.assert_allclose(residual, [0.005, -0.02], atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_h1_jacobian_matches_numerical(seed):
    rng = np.random.default_rng(seed)
    sdf = SphereSdf()
    rest = _random_pose(rng)
    points = rng.normal(0, 0.03, (12, 3))

    def error(pose: gtsam.Pose3) -> np.ndarray:
        return geometric_consistency_error(pose.matrix(), points, sdf)[0]

    _, analytic = geometric_consistency_error(rest, points, sdf, jacobian=True)
    numeric = numericalDerivative11(error, gtsam.Pose3(rest), 1e-6)
    np.testing.assert_allclose(analytic, numeric, atol=1e-6)


# ----------------------------------------------------------------------------- h2
def test_h2_residual_by_hand():
    # Object points 2 mm below and 3 mm above the floor: only the first penetrates.
    samples = np.array([[0.0, 0.0, -0.002], [0.0, 0.0, 0.003]])
    residual, _ = non_penetration_error(np.eye(4), np.eye(4), np.eye(4), samples, PlaneSdf())
    np.testing.assert_allclose(residual, [-0.002, 0.0], atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_h2_jacobian_matches_numerical(seed):
    rng = np.random.default_rng(seed)
    sdf = SphereSdf(radius_m=0.05, center_m=(0.0, 0.0, 0.0))
    rest, world_T_gripper, in_hand_T = (_random_pose(rng, 0.01) for _ in range(3))
    samples = rng.normal(0, 0.04, (20, 3))
    value, _ = non_penetration_error(rest, world_T_gripper, in_hand_T, samples, sdf)
    # Away from the hinge's kink: keep samples clearly in or out.
    world_T_object = world_T_gripper @ in_hand_T @ rest
    raw = sdf.value(samples @ world_T_object[:3, :3].T + world_T_object[:3, 3])
    samples = samples[np.abs(raw) > 1e-4]

    def error(pose: gtsam.Pose3) -> np.ndarray:
        return non_penetration_error(pose.matrix(), world_T_gripper, in_hand_T, samples, sdf)[0]

    _, analytic = non_penetration_error(
        rest, world_T_gripper, in_hand_T, samples, sdf, jacobian=True
    )
    numeric = numericalDerivative11(error, gtsam.Pose3(rest), 1e-7)
    np.testing.assert_allclose(analytic, numeric, atol=1e-6)
    assert np.any(value < 0) and np.any(value == 0)


# ----------------------------------------------------------------------------- h3
def test_h3_residual_by_hand():
    # The object (a 20 mm sphere at the rest pose origin) is held 30 mm above the floor;
    # a contact guess 1 mm above the floor under it is 1 mm from the floor and 9 mm from it.
    world_T_gripper = make_pose(translation_m=[0.0, 0.0, 0.03])
    contact = np.array([0.0, 0.0, 0.001])
    residual, _, _ = contact_kinematics_error(
        np.eye(4), contact, world_T_gripper, np.eye(4), PlaneSdf(), SphereSdf()
    )
    np.testing.assert_allclose(residual, [0.001, 0.009], atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_h3_jacobians_match_numerical(seed):
    rng = np.random.default_rng(seed)
    env, obj = SphereSdf(0.05, (0.0, 0.0, -0.05)), SphereSdf(0.02)
    rest, world_T_gripper, in_hand_T = (_random_pose(rng, 0.01) for _ in range(3))
    contact = rng.normal(0, 0.02, 3)

    def error(pose: gtsam.Pose3, point: np.ndarray) -> np.ndarray:
        return contact_kinematics_error(pose.matrix(), point, world_T_gripper, in_hand_T, env, obj)[
            0
        ]

    _, jac_rest, jac_contact = contact_kinematics_error(
        rest, contact, world_T_gripper, in_hand_T, env, obj, jacobian=True
    )
    pose = gtsam.Pose3(rest)
    np.testing.assert_allclose(
        jac_rest, numericalDerivative21(error, pose, contact, 1e-7), atol=1e-6
    )
    np.testing.assert_allclose(
        jac_contact, numericalDerivative22(error, pose, contact, 1e-7), atol=1e-6
    )


# ----------------------------------------------------------------------------- h4
def test_h4_residual_by_hand():
    # 2 N straight up, applied 50 mm below and 10 mm beside a gripper at the origin
    # (identity pose): torque = p × f = (0.01, 0, -0.05) × (0, 0, 2) = (0, -0.02, 0).
    residual, _, _ = force_balance_error(
        np.array([0.01, 0.0, -0.05]), np.array([0.0, 0.0, 2.0]), np.eye(4), np.zeros(6)
    )
    np.testing.assert_allclose(residual, [0, 0, 2.0, 0, -0.02, 0], atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_h4_jacobians_match_numerical(seed):
    rng = np.random.default_rng(seed)
    world_T_gripper = _random_pose(rng, 0.05)
    wrench = rng.normal(0, 1, 6)
    contact, force = rng.normal(0, 0.05, 3), rng.normal(0, 3, 3)

    def error(point, vector):
        return force_balance_error(point, vector, world_T_gripper, wrench)[0]

    _, jac_contact, jac_force = force_balance_error(contact, force, world_T_gripper, wrench, True)
    np.testing.assert_allclose(jac_contact, numericalDerivative21(error, contact, force), atol=1e-6)
    np.testing.assert_allclose(jac_force, numericalDerivative22(error, contact, force), atol=1e-6)


# ----------------------------------------------------------------------------- GTSAM glue
def test_custom_factors_report_the_same_jacobians_as_the_error_functions():
    """The GTSAM wrappers pass keys, values and Jacobians through unchanged."""
    rng = np.random.default_rng(7)
    sphere, floor = SphereSdf(), PlaneSdf(-0.03)
    rest, world_T_gripper = _random_pose(rng, 0.005), make_pose(translation_m=[0, 0, 0.001])
    contact, force = np.array([0.0, 0.0, -0.02]), np.array([0.1, 0.2, 3.0])
    rest_key, contact_key, force_key = (
        gtsam.symbol("o", 0),
        gtsam.symbol("c", 1),
        gtsam.symbol("f", 1),
    )
    values = gtsam.Values()
    values.insert(rest_key, gtsam.Pose3(rest))
    values.insert(contact_key, contact)
    values.insert(force_key, force)
    points = rng.normal(0, 0.03, (8, 3))
    samples = rng.normal(0, 0.03, (8, 3))
    factors = [
        geometric_consistency_factor(rest_key, points, sphere, 1e-3),
        non_penetration_factor(rest_key, world_T_gripper, np.eye(4), samples, floor, 1e-3),
        contact_kinematics_factor(
            rest_key, contact_key, world_T_gripper, np.eye(4), floor, sphere, 1e-3
        ),
        force_balance_factor(contact_key, force_key, world_T_gripper, np.zeros(6), 0.1, 0.01),
    ]
    for factor in factors:
        linear = factor.linearize(values)
        jacobian, rhs = linear.jacobian()
        assert np.all(np.isfinite(jacobian)) and np.all(np.isfinite(rhs))
        assert factor.error(values) >= 0
    h1_residual, h1_jac = geometric_consistency_error(rest, points, sphere, jacobian=True)
    jacobian, rhs = factors[0].linearize(values).jacobian()
    np.testing.assert_allclose(jacobian, h1_jac / 1e-3, rtol=1e-9)
    np.testing.assert_allclose(rhs, -h1_residual / 1e-3, rtol=1e-9)


def test_huber_residual_gives_the_huber_cost_and_its_derivative():
    residual = np.array([0.5, -2.0, 3.0])
    jacobian = np.ones((3, 2))
    robust, robust_jac = huber_residual(residual, jacobian, threshold=1.0)
    huber = np.where(np.abs(residual) <= 1.0, residual**2 / 2, np.abs(residual) - 0.5)
    np.testing.assert_allclose(robust**2 / 2, huber)
    # d(r'^2/2)/dr = ρ'(r): r inside, ±threshold outside.
    np.testing.assert_allclose(robust * robust_jac[:, 0], [0.5, -1.0, 1.0])
    same, _ = huber_residual(residual, None, threshold=0.0)
    np.testing.assert_array_equal(same, residual)


def test_factors_on_the_real_object_sdf_match_numerical():
    """The same Jacobian check on a grid SDF of a real mesh (inside cells, not on faces)."""
    from estimation.geometry.sdf import ExactSignedDistance, SdfConfig, signed_distance_field

    mesh = trimesh.creation.box((0.03, 0.02, 0.05))
    sdf = signed_distance_field(mesh, SdfConfig(voxel_m=1e-3, padding_m=0.01))
    rng = np.random.default_rng(3)
    rest = _random_pose(rng, 0.002)
    points = mesh.sample(30, seed=1) + rng.normal(0, 3e-4, (30, 3))
    points = points @ rest[:3, :3].T + rest[:3, 3]

    def error(pose: gtsam.Pose3) -> np.ndarray:
        return geometric_consistency_error(pose.matrix(), points, sdf)[0]

    _, analytic = geometric_consistency_error(rest, points, sdf, jacobian=True)
    numeric = numericalDerivative11(error, gtsam.Pose3(rest), 1e-8)
    close = np.all(np.abs(analytic - numeric) < 1e-4, axis=1)
    assert close.mean() > 0.9  # rows on a cell face are kinks of the trilinear interpolant
    env = ExactSignedDistance(trimesh.creation.box(bounds=[[-0.1, -0.1, -0.01], [0.1, 0.1, 0.0]]))
    value, gradient = env.value_and_gradient(np.array([[0.0, 0.0, 0.004], [0.01, 0.0, -0.002]]))
    np.testing.assert_allclose(value, [0.004, -0.002], atol=1e-9)
    np.testing.assert_allclose(gradient[:, 2], [1.0, 1.0], atol=1e-6)


class _Opaque:
    """An SDF the factors do not recognise, so they take the reference path."""

    def __init__(self, sdf):
        self.value, self.value_and_gradient = sdf.value, sdf.value_and_gradient


def _linearized(factor, values):
    jacobian, rhs = factor.linearize(values).jacobian()
    return jacobian, rhs, factor.error(values)


def test_the_compiled_factors_match_the_reference_path(monkeypatch):
    """With a grid object SDF and an exact environment, h1-h3 run as one compiled call each
    (``estimation.factors.kernels``): the same residuals and Jacobians as the reference
    functions, for points on the grid and off it (where they fall back), with the h2 search
    hint or without, and the Jacobians against numerical derivatives of the compiled error."""
    from estimation.factors import kernels as factor_kernels
    from estimation.geometry.sdf import ExactSignedDistance, SdfConfig, signed_distance_field

    calls = {}

    def counting(name):
        kernel = getattr(factor_kernels, name)

        def counted(*args):
            calls[name] = calls.get(name, 0) + 1
            return kernel(*args)

        return counted

    for name in ("geometric_consistency", "non_penetration", "contact_kinematics"):
        monkeypatch.setattr(factor_kernels, name, counting(name))
    mesh = trimesh.creation.box((0.03, 0.02, 0.05))
    object_sdf = signed_distance_field(mesh, SdfConfig(voxel_m=1e-3, padding_m=0.005))
    environment = ExactSignedDistance(
        trimesh.creation.box(bounds=[[-0.1, -0.1, -0.02], [0.1, 0.1, 0.0]])
    )
    rng = np.random.default_rng(11)
    rest_key, contact_key, force_key = (
        gtsam.symbol(s, i) for s, i in (("o", 0), ("c", 1), ("f", 1))
    )
    for trial in range(4):
        rest = _random_pose(rng, 0.002)
        # The object's lowest point about 1 mm into the floor, so that h2 has rows to fit.
        world_T_gripper = make_pose(translation_m=[0.0, 0.0, 0.03])
        samples = mesh.sample(60, seed=trial)
        world_z = (samples @ rest[:3, :3].T + rest[:3, 3] + world_T_gripper[:3, 3])[:, 2]
        world_T_gripper[2, 3] -= world_z.min() + 1e-3
        points = mesh.sample(40, seed=10 + trial) + rng.normal(0, 5e-4, (40, 3))
        points = points @ rest[:3, :3].T + rest[:3, 3]
        if trial % 2:  # a few points off the grid: the compiled h1 falls back
            points[:3] += 0.05
        contact = (world_T_gripper @ rest @ np.append(samples[np.argmin(world_z)], 1.0))[:3]
        contact = contact + rng.normal(0, 3e-4, 3) + (0.1 if trial == 3 else 0.0)
        values = gtsam.Values()
        values.insert(rest_key, gtsam.Pose3(rest))
        values.insert(contact_key, contact)
        values.insert(force_key, np.array([0.0, 0.0, 2.0]))
        pairs = [
            (
                geometric_consistency_factor(rest_key, points, object_sdf, 1e-3, 1.345),
                geometric_consistency_factor(rest_key, points, _Opaque(object_sdf), 1e-3, 1.345),
            ),
            (
                non_penetration_factor(
                    rest_key, world_T_gripper, np.eye(4), samples, environment, 5e-4,
                    rest_T_guess=rest @ pose_from_rotvec([0.02, 0, 0], [0.001, 0, 0]),
                ),
                non_penetration_factor(
                    rest_key, world_T_gripper, np.eye(4), samples, _Opaque(environment), 5e-4
                ),
            ),
            (
                contact_kinematics_factor(
                    rest_key, contact_key, world_T_gripper, np.eye(4), environment, object_sdf, 1e-3
                ),
                contact_kinematics_factor(
                    rest_key, contact_key, world_T_gripper, np.eye(4), _Opaque(environment),
                    _Opaque(object_sdf), 1e-3,
                ),
            ),
        ]  # fmt: skip
        for compiled, reference in pairs:
            for got, want in zip(
                _linearized(compiled, values), _linearized(reference, values), strict=True
            ):
                np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
        penetrating = pairs[1][0].unwhitenedError(values)
        assert (penetrating < 0).sum() >= 1
        # Jacobians of the compiled errors against numerical derivatives (h3 in o_r and c).
        h3 = pairs[2][0]

        def h3_error(pose, point, factor=h3):
            local = gtsam.Values()
            local.insert(rest_key, pose)
            local.insert(contact_key, point)
            return factor.unwhitenedError(local)

        jacobian, _ = h3.linearize(values).jacobian()
        np.testing.assert_allclose(
            jacobian[:, :6] * 1e-3,
            numericalDerivative21(h3_error, gtsam.Pose3(rest), contact, 1e-7),
            atol=2e-5,
        )
        np.testing.assert_allclose(
            jacobian[:, 6:] * 1e-3,
            numericalDerivative22(h3_error, gtsam.Pose3(rest), contact, 1e-7),
            atol=2e-5,
        )
    assert min(calls.values()) >= 4 and len(calls) == 3  # the compiled path did run


@pytest.mark.parametrize("compiled", [True, False])
def test_a_contact_step_factor_is_its_three_factors_stacked(compiled):
    """h2, h3 and h4 as one factor: its error is the three factors' sum and its Jacobian
    their blocks (zero where a factor does not see a variable), compiled or not; and its
    Jacobian matches numerical derivatives in o_r, c and f."""
    from estimation.geometry.sdf import ExactSignedDistance, SdfConfig, signed_distance_field

    mesh = trimesh.creation.box((0.03, 0.02, 0.05))
    object_sdf = signed_distance_field(mesh, SdfConfig(voxel_m=1e-3, padding_m=0.005))
    environment = ExactSignedDistance(
        trimesh.creation.box(bounds=[[-0.1, -0.1, -0.02], [0.1, 0.1, 0.0]])
    )
    if not compiled:
        object_sdf, environment = _Opaque(object_sdf), _Opaque(environment)
    rng = np.random.default_rng(13)
    keys = [gtsam.symbol("o", 0), gtsam.symbol("c", 2), gtsam.symbol("f", 2)]
    rest = _random_pose(rng, 0.002)
    world_T_gripper = pose_from_rotvec(rng.normal(0, 0.2, 3), [0.01, -0.02, 0.03])
    samples = mesh.sample(50, seed=4)
    world_z = (samples @ (world_T_gripper @ rest)[:3, :3].T)[:, 2]
    world_T_gripper[2, 3] -= (world_T_gripper @ rest)[2, 3] + world_z.min() + 8e-4
    lowest = (world_T_gripper @ rest @ np.append(samples[np.argmin(world_z)], 1.0))[:3]
    contact, force = lowest + rng.normal(0, 3e-4, 3), np.array([0.3, -0.2, 2.5])
    wrench = rng.normal(0, [0.5, 0.5, 0.5, 0.01, 0.01, 0.01])
    values = gtsam.Values()
    values.insert(keys[0], gtsam.Pose3(rest))
    values.insert(keys[1], contact)
    values.insert(keys[2], force)
    sigmas = (5e-4, 1e-3, 0.6, 0.012)
    step = contact_step_factor(
        *keys, world_T_gripper, np.eye(4), samples, environment, object_sdf, wrench, sigmas,
        rest_T_guess=rest,
    )  # fmt: skip
    parts = [
        non_penetration_factor(keys[0], world_T_gripper, np.eye(4), samples, environment, 5e-4),
        contact_kinematics_factor(
            keys[0], keys[1], world_T_gripper, np.eye(4), environment, object_sdf, 1e-3
        ),
        force_balance_factor(keys[1], keys[2], world_T_gripper, wrench, 0.6, 0.012),
    ]
    assert (parts[0].unwhitenedError(values) < 0).sum() >= 1  # h2 has rows that bite
    assert step.error(values) == pytest.approx(sum(p.error(values) for p in parts), rel=1e-12)
    np.testing.assert_allclose(
        step.unwhitenedError(values),
        np.concatenate([p.unwhitenedError(values) for p in parts]),
        rtol=0,
        atol=1e-15,
    )
    jacobian, _ = step.linearize(values).jacobian()  # whitened; columns o_r, c, f
    n = len(samples)
    h2_jac, _ = parts[0].linearize(values).jacobian()
    h3_jac, _ = parts[1].linearize(values).jacobian()
    h4_jac, _ = parts[2].linearize(values).jacobian()
    np.testing.assert_allclose(jacobian[:n, :6], h2_jac, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(jacobian[n : n + 2, :9], h3_jac, rtol=1e-12, atol=1e-12)
    assert not jacobian[n : n + 2, 9:].any()
    np.testing.assert_allclose(jacobian[n + 2 :, 6:], h4_jac, rtol=1e-12, atol=1e-12)
    assert not jacobian[:n, 6:].any() and not jacobian[n + 2 :, :6].any()

    def unwhitened(pose, point, vector):
        local = gtsam.Values()
        local.insert(keys[0], pose)
        local.insert(keys[1], point)
        local.insert(keys[2], vector)
        return step.unwhitenedError(local)

    whitening = np.concatenate([np.full(n, 5e-4), [1e-3] * 2, [0.6] * 3, [0.012] * 3])
    analytic = jacobian * whitening[:, None]
    pose = gtsam.Pose3(rest)
    numeric = np.hstack(
        [
            numericalDerivative31(unwhitened, pose, contact, force, 1e-7),
            numericalDerivative32(unwhitened, pose, contact, force, 1e-7),
            numericalDerivative33(unwhitened, pose, contact, force, 1e-7),
        ]
    )
    np.testing.assert_allclose(analytic, numeric, atol=2e-5)


@pytest.mark.parametrize("sigmas", [(5e-4, 1e-3, 0.6), (5e-4, 0.0, 0.6, 0.012), (np.nan, 1, 1, 1)])
def test_a_contact_step_factor_refuses_bad_sigmas(sigmas):
    keys = [gtsam.symbol("o", 0), gtsam.symbol("c", 1), gtsam.symbol("f", 1)]
    with pytest.raises(ValueError, match="four positive numbers"):
        contact_step_factor(
            *keys, np.eye(4), np.eye(4), np.zeros((3, 3)), PlaneSdf(), SphereSdf(), np.zeros(6),
            sigmas,
        )  # fmt: skip
