"""The figure overlay: projection into the image and the composed colours."""

from __future__ import annotations

import numpy as np
import pytest

from tacgraph_gym.sim.camera import CameraConfig, view_projection
from tacgraph_gym.sim.overlay import (
    ESTIMATE_CONTACT_RGB,
    ESTIMATE_RGB,
    TRUTH_CONTACT_RGB,
    TRUTH_RGB,
    CameraView,
    compose,
    project,
    rgba,
)

SIZE_PX = (80, 60)
TARGET_M = np.array([0.01, -0.02, 0.03])


@pytest.fixture(scope="module")
def camera() -> CameraView:
    config = CameraConfig(resolution_px=(SIZE_PX[1], SIZE_PX[0]))
    view, projection = view_projection(config, TARGET_M)
    return CameraView(view, projection, SIZE_PX)


def _pixels(image: np.ndarray, rgb) -> int:
    return int(np.all(image == rgb, axis=-1).sum())


def test_the_camera_target_projects_to_the_image_centre(camera):
    # PyBullet computes its matrices in float32.
    np.testing.assert_allclose(project(camera, TARGET_M), np.array(SIZE_PX) / 2, atol=1e-4)


def test_a_point_behind_the_camera_has_no_pixel(camera):
    view_m = np.asarray(camera.view).reshape(4, 4).T
    camera_world = np.linalg.inv(view_m)[:3, 3]
    behind = camera_world + (camera_world - TARGET_M)
    assert project(camera, behind) is None


def test_compose_outlines_both_objects_and_draws_both_contacts(camera):
    width_px, height_px = SIZE_PX
    background = np.full((height_px, width_px, 3), 200, np.uint8)
    truth_mask = np.zeros((height_px, width_px), bool)
    truth_mask[10:40, 10:40] = True
    estimate_mask = np.zeros_like(truth_mask)
    estimate_mask[20:50, 30:70] = True
    image = compose(
        camera, background, truth_mask, background, estimate_mask, TARGET_M, TARGET_M + 0.01
    )
    assert image.dtype == np.uint8 and image.shape == (height_px, width_px, 3)
    for colour in (TRUTH_RGB, ESTIMATE_RGB, TRUTH_CONTACT_RGB, ESTIMATE_CONTACT_RGB):
        assert _pixels(image, colour) > 0
    # Without contacts and without an estimate the image is the truth with its outline.
    plain = compose(
        camera, background, truth_mask, background, np.zeros_like(truth_mask), None, None
    )
    assert _pixels(plain, TRUTH_RGB) > 0 and _pixels(plain, ESTIMATE_RGB) == 0


def test_bullet_colours_are_opaque_and_in_unit_range():
    assert rgba((255, 0, 51)) == [1.0, 0.0, 0.2, 1.0]
