"""SCOPE's contact particle filter: the friction-cone fit, localisation, resampling."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from estimation.baselines.contact_particle_filter import (
    ContactParticleFilter,
    ContactParticleFilterConfig,
    fit_cone_wrench,
    low_variance_resample,
    object_surface,
)
from estimation.geometry.se3 import pose_from_rotvec, transform_points

BOX = trimesh.creation.box((0.03, 0.02, 0.075))
GRIPPER_T_BOX = pose_from_rotvec([0.2, -0.1, 0.3], [0.002, -0.001, 0.04])


def _box_wrench(object_p, object_f):
    """The grasp wrench of a force on the box at a point, both in the box frame."""
    point = transform_points(GRIPPER_T_BOX, object_p[None])[0]
    force = GRIPPER_T_BOX[:3, :3] @ object_f
    return np.concatenate([force, np.cross(point, force)])


def test_cone_fit_is_exact_inside_the_cone_and_rejects_a_pull():
    config = ContactParticleFilterConfig()
    surface = object_surface(BOX, config)
    index = int(np.argmin(surface.object_p_points[:, 2]))  # a sample on the bottom face
    object_p = surface.object_p_points[index]
    push = np.array([0.4, -0.3, 4.0])  # into the box (+z on its bottom face), 12° off normal
    points = transform_points(GRIPPER_T_BOX, object_p[None])
    rays = surface.object_f_rays[index][None] @ GRIPPER_T_BOX[:3, :3].T
    chi2, force = fit_cone_wrench(points, rays, _box_wrench(object_p, push), 0.3, 0.006)
    assert chi2[0] < 1e-6
    np.testing.assert_allclose(force[0], GRIPPER_T_BOX[:3, :3] @ push, atol=1e-6)
    chi2, _ = fit_cone_wrench(points, rays, _box_wrench(object_p, -push), 0.3, 0.006)
    assert chi2[0] > 100.0  # a pull fits no force the contact can push with


def test_contact_particle_filter_localises_a_known_contact_on_a_box():
    config = ContactParticleFilterConfig(particles=100)
    contact_filter = ContactParticleFilter(object_surface(BOX, config), config)
    object_p = np.array([0.008, -0.004, -0.0375])  # on the bottom face
    push = np.array([0.5, -0.3, 4.0])
    wrench = _box_wrench(object_p, push)
    rng = np.random.default_rng(0)
    particles = contact_filter.initial(1, rng)
    for _ in range(15):
        moved, fit = contact_filter.step(particles, GRIPPER_T_BOX[None], wrench, rng)
        particles = contact_filter.resample(moved, fit, rng)
    best = int(np.argmax(fit.weights[0]))
    found = contact_filter.surface.object_p_points[moved[0, best]]
    assert np.linalg.norm(found - object_p) < 3e-3
    np.testing.assert_allclose(
        fit.gripper_f_contacts[0, best], GRIPPER_T_BOX[:3, :3] @ push, atol=0.3
    )
    # Most of the particle mass has gathered near the contact.
    spread = np.linalg.norm(contact_filter.surface.object_p_points[particles[0]] - object_p, axis=1)
    assert np.mean(spread < 8e-3) > 0.5


def test_low_variance_resampling_is_proportional_and_refuses_bad_weights():
    rng = np.random.default_rng(0)
    indices = low_variance_resample(np.array([0.0, 3.0, 1.0, 0.0]), rng)
    assert sorted(indices.tolist()) == [1, 1, 1, 2]
    for weights in (np.zeros(3), np.array([1.0, -1.0]), np.array([np.nan, 1.0])):
        with pytest.raises(ValueError):
            low_variance_resample(weights, rng)


def test_bad_configs_and_misuse_are_refused():
    for build, message in [
        (lambda: ContactParticleFilterConfig(cone_rays=2), "cone_rays"),
        (lambda: ContactParticleFilterConfig(step_m=float("nan")), "step_m must be finite"),
    ]:
        with pytest.raises(ValueError, match=message):
            build()
    with pytest.raises(ValueError, match="shape"):
        fit_cone_wrench(np.zeros((2, 3)), np.zeros((2, 8, 3)), np.zeros(5), 0.3, 0.006)
    contact_filter = ContactParticleFilter(object_surface(BOX))
    with pytest.raises(ValueError, match="pose hypotheses"):
        contact_filter.step(
            np.zeros((2, 30), int), GRIPPER_T_BOX[None], np.zeros(6), np.random.default_rng(0)
        )
