"""Tests for sensors that differ: the variation's draws and what the renderer does with them."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from estimation.geometry.se3 import pose_from_rotvec
from tacgraph_gym.tactile.markers import rest_markers
from tacgraph_gym.tactile.pad import GelPadConfig, PadRenderer, with_pad_stream
from tacgraph_gym.tactile.sensors import HELD_OUT_BAND, SensorPair, SensorVariation

NOMINAL = GelPadConfig()
BOX = trimesh.creation.box((0.01, 0.01, 0.01))


def test_a_draw_is_seeded_and_moves_every_parameter_within_its_spread():
    variation = SensorVariation()
    first = variation.draw(np.random.default_rng(0))
    assert first == variation.draw(np.random.default_rng(0))
    assert first != variation.draw(np.random.default_rng(1))
    assert abs(first.gel_thickness_m - NOMINAL.gel_thickness_m) <= variation.gel_thickness_m
    assert max(abs(v) for v in first.camera_offset_px) <= variation.camera_offset_px
    assert 0 <= first.focus_blur_px <= variation.focus_blur_px
    assert NOMINAL.image_noise_std <= first.image_noise_std <= NOMINAL.image_noise_std + 1.0


def test_a_draw_about_another_sensor_moves_its_print_and_camera_from_that_sensor_s():
    """The marker print and the camera pose move from the nominal's own values (a grid
    printed smaller or a camera rolled stays so), by the same deviations as about the
    default pad: the default's draws, and so the shipped data's sensors, are unchanged."""
    variation = SensorVariation()
    custom = dataclasses.replace(
        NOMINAL,
        marker_spacing_scale=0.8,
        marker_offset_px=(1.0, -2.0),
        camera_offset_px=(0.5, 0.25),
        camera_roll_rad=0.05,
    )
    about_default = variation.draw(np.random.default_rng(4))
    about_custom = variation.draw(np.random.default_rng(4), custom)
    assert about_custom.marker_spacing_scale / 0.8 == pytest.approx(
        about_default.marker_spacing_scale / NOMINAL.marker_spacing_scale
    )
    np.testing.assert_allclose(
        np.subtract(about_custom.marker_offset_px, about_default.marker_offset_px), (1.0, -2.0)
    )
    np.testing.assert_allclose(
        np.subtract(about_custom.camera_offset_px, about_default.camera_offset_px), (0.5, 0.25)
    )
    assert about_custom.camera_roll_rad == pytest.approx(0.05 + about_default.camera_roll_rad)


def test_held_out_sensors_lie_outside_every_training_sensors_range():
    variation = SensorVariation()
    rng = np.random.default_rng(2)
    train = [variation.draw(rng) for _ in range(50)]
    held_out = [variation.draw(rng, band=HELD_OUT_BAND) for _ in range(50)]

    def deviation(pad: GelPadConfig) -> float:
        return abs(pad.gel_thickness_m - NOMINAL.gel_thickness_m)

    assert max(map(deviation, train)) <= min(map(deviation, held_out)) + 1e-12


def test_a_pair_scales_the_grasp_with_its_gels():
    pair = SensorVariation().draw_pair(np.random.default_rng(3))
    assert isinstance(pair, SensorPair) and pair.left != pair.right
    assert 0.9 <= pair.stiffness_scale <= 1.1
    grasp = pair.grasp()
    assert grasp.stiffness_n_per_m[1] == pytest.approx(4000.0 * pair.stiffness_scale)


def test_bad_bands_are_refused():
    with pytest.raises(ValueError, match="0 <= low <= high"):
        SensorVariation().draw(np.random.default_rng(0), band=(1.0, 0.5))
    with pytest.raises(ValueError, match="must be >= 0"):
        SensorVariation(led_intensity=-0.1)


def test_two_sensors_of_one_renderer_see_different_rest_images_and_grids():
    pair = SensorVariation().draw_pair(np.random.default_rng(4))
    renderer = PadRenderer(BOX, pair.left, pair.right)
    left, right = renderer.background_rgb("left"), renderer.background_rgb("right")
    assert np.abs(left.astype(int) - right.astype(int)).mean() > 2.0
    grids = [rest_markers(image, NOMINAL.marker_grid) for image in (left, right)]
    assert np.abs(grids[0] - grids[1]).max() > 0.5  # the prints and cameras differ


def test_a_camera_offset_moves_the_image_and_the_markers_together():
    shifted = dataclasses.replace(NOMINAL, camera_offset_px=(3.0, 0.0), image_noise_std=0.0)
    nominal = rest_markers(PadRenderer(BOX).background_rgb("left"), NOMINAL.marker_grid)
    moved = rest_markers(PadRenderer(BOX, shifted).background_rgb("left"), NOMINAL.marker_grid)
    np.testing.assert_allclose(moved - nominal, np.tile([-3.0, 0.0], (len(nominal), 1)), atol=0.25)


def test_a_marker_offset_moves_the_markers_and_not_the_contact():
    cylinder = trimesh.creation.cylinder(radius=0.01, height=0.04, sections=64)
    printed = dataclasses.replace(NOMINAL, marker_offset_px=(0.0, 2.0), image_noise_std=0.0)
    rng = np.random.default_rng(5)
    gap = 0.018
    a, _ = PadRenderer(cylinder).render(np.eye(4), np.eye(4), gap, rng)
    b, _ = PadRenderer(cylinder, printed).render(np.eye(4), np.eye(4), gap, rng)
    np.testing.assert_array_equal(a.depth_m, b.depth_m)
    np.testing.assert_allclose(
        b.marker_rest_px - a.marker_rest_px, np.tile([0.0, 2.0], (len(a.marker_rest_px), 1))
    )


def test_shot_noise_grows_with_the_light():
    noisy = dataclasses.replace(NOMINAL, image_noise_std=0.0, shot_noise=0.5)
    renderer = PadRenderer(BOX, noisy)
    gap = 0.03  # nothing touches
    a, _ = renderer.render(np.eye(4), np.eye(4), gap, np.random.default_rng(6))
    b, _ = renderer.render(np.eye(4), np.eye(4), gap, np.random.default_rng(7))
    difference = a.rgb.astype(float) - b.rgb.astype(float)
    level = renderer.background_rgb("left").astype(float)
    bright, dark = level > 150, level < 90
    assert difference[bright].std() > 1.3 * difference[dark].std()


def test_pads_of_another_resolution_are_refused():
    with pytest.raises(ValueError, match="share resolution_px"):
        PadRenderer(BOX, NOMINAL, GelPadConfig.gelsight_mini())


def test_a_stream_ends_at_the_observed_reading_and_starts_near_rest():
    cylinder = trimesh.creation.cylinder(radius=0.01, height=0.04, sections=64)
    renderer = PadRenderer(cylinder)
    in_hand = pose_from_rotvec([0.0, 0.08, 0.0], [0.001, 0.0, 0.0])
    rng = np.random.default_rng(8)
    gap = 0.018
    left, right = renderer.render(in_hand, in_hand, gap, rng)
    rest, _ = renderer.render(np.eye(4), np.eye(4), gap, rng)
    left, right = with_pad_stream(renderer, left, right, in_hand, np.eye(4), gap, 4, rng)
    assert len(left.stream_rgb) == len(right.stream_rgb) == 3
    images = [*left.stream_rgb, left.rgb]
    to_rest = [np.abs(image.astype(int) - rest.rgb.astype(int)).mean() for image in images]
    assert to_rest == sorted(to_rest)  # each frame farther from rest than the last
