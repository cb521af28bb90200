"""Tests for the GelSight-like pad renderer: geometry, markers, images, input checks."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from PIL import Image

from estimation.geometry.se3 import make_pose, pose_from_rotvec, transform_points
from estimation.validate import check_rigid_transform
from tacgraph_gym.tactile.pad import GelPadConfig, PadReading, PadRenderer

SQUEEZE_M = 0.001  # each gel is pressed in by this much
CONFIG = GelPadConfig()
PITCH_M = CONFIG.pixel_pitch_m[0]  # square pixels: 0.15 mm
ROT_Y_90 = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # object z -> gripper x


@pytest.fixture(scope="module")
def box_renderer():
    """A 20 x 20 x 40 mm box (x, y, z of its frame)."""
    return PadRenderer(trimesh.creation.box((0.02, 0.02, 0.04)))


@pytest.fixture(scope="module")
def cylinder_renderer():
    """A 20 mm diameter, 40 mm long cylinder, axis along its z."""
    return PadRenderer(trimesh.creation.cylinder(radius=0.01, height=0.04, sections=128))


def _pad_xy(renderer: PadRenderer) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) pad x and pad y of every pixel centre, m."""
    height, width = renderer.config.resolution_px
    x = (np.arange(width) + 0.5 - width / 2) * PITCH_M
    y = (np.arange(height) + 0.5 - height / 2) * PITCH_M
    return np.meshgrid(x, y)


def _on_surface_distance_m(renderer, gripper_T_object, points_gripper) -> np.ndarray:
    mesh = renderer.mesh.copy()
    mesh.apply_transform(gripper_T_object)
    _, distance, _ = trimesh.proximity.closest_point(mesh, points_gripper)
    return distance


def test_pad_frames_are_rigid_and_face_each_other():
    gap = 0.02
    left = PadRenderer.gripper_T_pad("left", gap)
    right = PadRenderer.gripper_T_pad("right", gap)
    for pose in (left, right):
        check_rigid_transform("gripper_T_pad", pose)
        np.testing.assert_array_equal(pose[:3, 0], [0.0, 0.0, 1.0])  # columns along +z_g
    np.testing.assert_array_equal(left[:3, 3], [0.0, -gap / 2, 0.0])
    np.testing.assert_array_equal(right[:3, 3], [0.0, gap / 2, 0.0])
    np.testing.assert_array_equal(left[:3, 2], [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(right[:3, 2], [0.0, -1.0, 0.0])
    np.testing.assert_array_equal(left[:3, 1], [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(right[:3, 1], [-1.0, 0.0, 0.0])


def test_box_depth_is_the_squeeze_inside_its_face_and_zero_outside(box_renderer):
    # Offset so that two of the box's edges cross the pad: x_g in [-6, 14] mm, z_g <= 8 mm.
    gripper_T_object = make_pose(None, [0.004, 0.0, -0.012])
    gap = 0.02 - 2 * SQUEEZE_M
    readings = box_renderer.render(gripper_T_object, np.eye(4), gap, np.random.default_rng(0))
    pad_x, pad_y = _pad_xy(box_renderer)
    for reading, gripper_x in zip(readings, (pad_y, -pad_y), strict=True):
        inside = (gripper_x > -0.006) & (pad_x < 0.008)
        np.testing.assert_array_equal(reading.depth_m > 0, inside)
        np.testing.assert_allclose(reading.depth_m[inside], SQUEEZE_M, atol=1e-9)
        assert np.all(reading.depth_m[~inside] == 0.0)


def test_cylinder_depth_matches_its_profile(cylinder_renderer):
    gripper_T_object = make_pose(ROT_Y_90)  # axis along gripper x: a strip across the columns
    gap = 0.02 - 2 * SQUEEZE_M
    for reading in cylinder_renderer.render(
        gripper_T_object, np.eye(4), gap, np.random.default_rng(0)
    ):
        pad_x, _ = _pad_xy(cylinder_renderer)  # pad x is gripper z on both pads
        expected = np.sqrt(np.maximum(0.01**2 - pad_x**2, 0.0)) - gap / 2
        assert abs(reading.depth_m.max() - SQUEEZE_M) < 5e-5
        # 128 facets: the polygon lies up to 3 um inside the circle.
        np.testing.assert_allclose(reading.depth_m, np.maximum(expected, 0.0), atol=1e-5)
        assert np.all(expected[reading.depth_m > 0] > -1e-5)


@pytest.mark.parametrize("name", ["box", "cylinder"])
def test_point_clouds_lie_on_the_object_on_their_own_side(name, box_renderer, cylinder_renderer):
    renderer = box_renderer if name == "box" else cylinder_renderer
    rest = make_pose(None, [0.0, 0.0, 0.0]) if name == "box" else make_pose(ROT_Y_90)
    gripper_T_object = pose_from_rotvec([0.02, -0.03, 0.05], [0.0005, 0.0002, -0.001]) @ rest
    gap = 0.02 - 2 * SQUEEZE_M
    left, right = renderer.render(gripper_T_object, np.eye(4), gap, np.random.default_rng(1))
    for reading, sign in ((left, -1.0), (right, 1.0)):
        contact = reading.depth_m > CONFIG.contact_threshold_m
        assert reading.points_gripper.shape == (contact.sum(), 3)
        assert len(reading.points_gripper) > 100
        assert np.all(sign * reading.points_gripper[:, 1] > 0)
        distance = _on_surface_distance_m(renderer, gripper_T_object, reading.points_gripper)
        assert distance.max() < 2e-4
        assert distance.max() < 1e-9  # they are the ray hits, exactly on the faces


def test_identity_in_hand_displacement_leaves_markers_at_rest(cylinder_renderer):
    readings = cylinder_renderer.render(
        make_pose(ROT_Y_90), np.eye(4), 0.018, np.random.default_rng(0)
    )
    markers = int(np.prod(cylinder_renderer.config.marker_grid))
    for reading in readings:
        assert reading.marker_rest_px.shape == (markers, 2)
        assert np.any(reading.depth_m > 0)
        np.testing.assert_array_equal(reading.marker_shift_px, np.zeros((markers, 2)))


@pytest.mark.parametrize("grid, scale", [((7, 9), 1.0), ((6, 8), 0.75)])
def test_the_models_geometry_puts_the_markers_where_the_renderer_prints_them(grid, scale):
    """The depth under each marker and the markers' positions, which the marker models read,
    come from the pad's geometry: for a grid printed smaller (inset from the edges) too."""
    from tacgraph_gym.tactile.data import pad_geometry

    pad = GelPadConfig(marker_grid=grid, marker_spacing_scale=scale)
    renderer = PadRenderer(trimesh.creation.box((0.01, 0.01, 0.01)), pad)
    reading = renderer.render(np.eye(4), np.eye(4), 0.03, np.random.default_rng(0))[0]
    np.testing.assert_allclose(
        pad_geometry(pad).marker_rest_px(), reading.marker_rest_px, atol=1e-9
    )
    margin_px = reading.marker_rest_px.min(axis=0)
    if scale < 1.0:  # the inset grid's outer dots lie farther inside than a half pitch
        assert np.all(margin_px > np.array([160 / grid[1], 120 / grid[0]]) / 2 + 5)


def test_sliding_along_the_fingers_shifts_contact_markers_along_the_columns():
    # A grid printed over the whole pad, so that some markers lie 5 mm past the contact strip.
    full_grid = GelPadConfig(marker_grid=(7, 9), marker_spacing_scale=1.0)
    cylinder = trimesh.creation.cylinder(radius=0.01, height=0.04, sections=128)
    renderer = PadRenderer(cylinder, full_grid)
    in_hand_T = make_pose(None, [0.0, 0.0, 0.001])  # 1 mm toward the fingertips
    gripper_T_object = in_hand_T @ make_pose(ROT_Y_90)
    readings = renderer.render(gripper_T_object, in_hand_T, 0.018, np.random.default_rng(0))
    half_width_m = np.sqrt(0.01**2 - 0.009**2)  # of the contact strip, around z_g = 1 mm
    for reading in readings:
        marker_x = (reading.marker_rest_px[:, 0] + 0.5 - 80) * PITCH_M
        from_strip_m = np.abs(marker_x - 0.001) - half_width_m
        in_contact = from_strip_m < -0.001
        far = from_strip_m > 0.005
        assert in_contact.sum() >= 14 and far.sum() >= 7
        shift = reading.marker_shift_px[in_contact]
        np.testing.assert_allclose(shift[:, 0], 0.001 / PITCH_M, atol=1e-6)
        np.testing.assert_allclose(shift[:, 1], 0.0, atol=1e-9)
        assert np.abs(reading.marker_shift_px[far]).max() < 0.05
        # The motion fades monotonically away from the patch.
        order = np.argsort(from_strip_m)
        assert np.all(np.diff(np.abs(reading.marker_shift_px[order, 0])) <= 1e-9)


def test_a_sphere_barely_touching_gives_a_small_patch():
    radius, squeeze = 0.008, 1e-4
    renderer = PadRenderer(trimesh.creation.icosphere(subdivisions=4, radius=radius))
    gap = 2 * radius - 2 * squeeze
    in_hand_T = pose_from_rotvec([0.0, 0.0, 0.02])
    left, right = renderer.render(in_hand_T, in_hand_T, gap, np.random.default_rng(0))
    # Hertz-free geometry: the patch where the sphere dips deeper than the threshold.
    patch_radius = np.sqrt(2 * radius * (squeeze - CONFIG.contact_threshold_m))
    expected_px = np.pi * patch_radius**2 / PITCH_M**2
    for reading in (left, right):
        contact = reading.depth_m > CONFIG.contact_threshold_m
        assert 0.3 * expected_px < contact.sum() < 1.5 * expected_px
        assert contact.sum() < 0.02 * contact.size
        assert abs(reading.depth_m.max() - squeeze) < 2e-5
        assert np.count_nonzero(reading.depth_m) < 0.05 * contact.size
        rows, cols = CONFIG.marker_grid
        corners = [0, cols - 1, (rows - 1) * cols, rows * cols - 1]
        assert np.abs(reading.marker_shift_px[corners]).max() < 1e-6


def test_no_contact_gives_the_background(box_renderer):
    far_away = make_pose(None, [0.0, 0.0, 0.1])
    for side, reading in zip(
        ("left", "right"),
        box_renderer.render(far_away, np.eye(4), 0.018, np.random.default_rng(0)),
        strict=True,
    ):
        assert isinstance(reading, PadReading)
        assert not np.any(reading.depth_m)
        assert reading.points_gripper.shape == (0, 3)
        np.testing.assert_array_equal(reading.marker_shift_px, 0.0)
        background = box_renderer.background_rgb(side)
        difference = reading.rgb.astype(int) - background
        assert np.abs(difference).max() <= 10  # noise only, std 1.5
        assert abs(difference.mean()) < 0.1


def test_rgb_is_uint8_and_contact_changes_it(cylinder_renderer, tmp_path):
    in_hand_T = make_pose(None, [0.0, 0.0, 0.001])
    readings = cylinder_renderer.render(
        in_hand_T @ make_pose(ROT_Y_90), in_hand_T, 0.018, np.random.default_rng(0)
    )
    for side, reading in zip(("left", "right"), readings, strict=True):
        background = cylinder_renderer.background_rgb(side)
        assert background.dtype == np.uint8 and background.shape == (120, 160, 3)
        assert reading.rgb.dtype == np.uint8 and reading.rgb.shape == (120, 160, 3)
        assert reading.depth_m.shape == (120, 160)
        difference = np.abs(reading.rgb.astype(int) - background).sum(axis=-1)
        # The rims of the strip light up; columns far from it stay background.
        assert difference.max() > 60
        pad_x, _ = _pad_xy(cylinder_renderer)
        assert np.median(difference[np.abs(pad_x - 0.001) > 0.0075]) < 10
        Image.fromarray(reading.rgb).save(tmp_path / f"cylinder_{side}.png")
        depth_u8 = np.uint8(255 * reading.depth_m / reading.depth_m.max())
        Image.fromarray(depth_u8).save(tmp_path / f"cylinder_{side}_depth.png")
    assert len(list(tmp_path.glob("*.png"))) == 4


def test_a_flat_press_dims_the_image_in_proportion_to_its_depth():
    """The near LEDs make a flat press's depth visible: with no slope anywhere, the membrane
    pressed d toward the camera meets their light at a lower angle and darkens by about
    d / (LED height behind the gel) of the LED light, deeper is darker."""
    config = GelPadConfig(image_noise_std=0.0)
    led_height_m = config.led_distance_m * np.tan(config.led_elevation_rad)
    darkening = []
    for squeeze_m in (0.0001, 0.0003, 0.0006):
        renderer = PadRenderer(trimesh.creation.box((0.04, 0.018 + 2 * squeeze_m, 0.06)), config)
        left, _ = renderer.render(np.eye(4), np.eye(4), 0.018, np.random.default_rng(0))
        np.testing.assert_allclose(left.depth_m, squeeze_m, atol=1e-9)  # the whole pad, flat
        background = renderer.background_rgb("left").astype(float)
        led_light = background - renderer._ambient_field
        no_marker = np.abs(left.rgb.astype(float) - background).sum(-1) < 40
        relative = (left.rgb - background)[no_marker].sum() / led_light[no_marker].sum()
        darkening.append(-relative)
        # Within 25 % of d / height (the in-plane distance to the LEDs varies over the pad).
        assert 0.75 < -relative / (squeeze_m / led_height_m) < 1.25
    assert darkening[0] < darkening[1] < darkening[2]


def test_leds_that_a_full_press_would_pass_are_refused():
    with pytest.raises(ValueError, match="led_distance_m"):
        GelPadConfig(led_distance_m=0.005)


def test_same_seed_gives_identical_readings(cylinder_renderer):
    in_hand_T = pose_from_rotvec([0.01, 0.0, 0.03], [0.0, 0.0005, 0.001])
    args = (in_hand_T @ make_pose(ROT_Y_90), in_hand_T, 0.018)
    first = cylinder_renderer.render(*args, np.random.default_rng(7))
    second = cylinder_renderer.render(*args, np.random.default_rng(7))
    other = cylinder_renderer.render(*args, np.random.default_rng(8))
    for a, b, c in zip(first, second, other, strict=True):
        for field in ("rgb", "depth_m", "marker_rest_px", "marker_shift_px", "points_gripper"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
        np.testing.assert_array_equal(a.depth_m, c.depth_m)
        assert not np.array_equal(a.rgb, c.rgb)


def test_other_resolutions_keep_the_geometry():
    config = GelPadConfig(resolution_px=(60, 80), marker_grid=(5, 6), image_noise_std=0.0)
    renderer = PadRenderer(trimesh.creation.box((0.02, 0.02, 0.04)), config)
    left, right = renderer.render(np.eye(4), np.eye(4), 0.018, np.random.default_rng(0))
    assert left.rgb.shape == (60, 80, 3) and left.marker_rest_px.shape == (30, 2)
    np.testing.assert_allclose(left.depth_m, SQUEEZE_M, atol=1e-9)
    np.testing.assert_array_equal(left.rgb, right.rgb)  # no noise, same flat contact


def test_points_transform_with_the_pad_pose(box_renderer):
    left, _ = box_renderer.render(np.eye(4), np.eye(4), 0.018, np.random.default_rng(0))
    pad_p = transform_points(np.linalg.inv(left.gripper_T_pad), left.points_gripper)
    np.testing.assert_allclose(pad_p[:, 2], -SQUEEZE_M, atol=1e-12)


@pytest.mark.parametrize(
    ("gripper_T_object", "in_hand_T", "gap_m", "match"),
    [
        (np.diag([2.0, 1.0, 1.0, 1.0]), np.eye(4), 0.018, "gripper_T_object"),
        (np.eye(3), np.eye(4), 0.018, "gripper_T_object"),
        (np.full((4, 4), np.nan), np.eye(4), 0.018, "gripper_T_object"),
        (np.eye(4), np.diag([1.0, 1.0, -1.0, 1.0]), 0.018, "in_hand_T"),
        (np.eye(4), np.eye(4), 0.0, "gap_m"),
        (np.eye(4), np.eye(4), -0.01, "gap_m"),
        (np.eye(4), np.eye(4), np.nan, "gap_m"),
        (np.eye(4), np.eye(4), "wide", "gap_m"),
    ],
)
def test_bad_render_inputs_raise(box_renderer, gripper_T_object, in_hand_T, gap_m, match):
    with pytest.raises(ValueError, match=match):
        box_renderer.render(gripper_T_object, in_hand_T, gap_m, np.random.default_rng(0))


def test_bad_side_gap_rng_config_and_mesh_raise(box_renderer):
    with pytest.raises(ValueError, match="side"):
        PadRenderer.gripper_T_pad("middle", 0.018)
    with pytest.raises(ValueError, match="gap_m"):
        PadRenderer.gripper_T_pad("left", np.inf)
    with pytest.raises(ValueError, match="side"):
        box_renderer.background_rgb("top")
    with pytest.raises(TypeError, match="Generator"):
        box_renderer.render(np.eye(4), np.eye(4), 0.018, 0)
    with pytest.raises(ValueError, match="resolution_px"):
        GelPadConfig(resolution_px=(0, 160))
    with pytest.raises(ValueError, match="mesh"):
        PadRenderer(trimesh.Trimesh())


def test_a_rolled_camera_shades_a_slope_by_the_gels_axes():
    """A ramp along the gel's x is lit as one, whichever way the camera's pixels run."""
    config = GelPadConfig(camera_roll_rad=0.2)
    renderer = PadRenderer(trimesh.creation.box((0.02, 0.02, 0.04)), config)
    height, width = config.resolution_px
    gel_x = renderer._pad_ray_origins[: height * width, 0].reshape(height, width)
    slope = 0.2
    depth_m = slope * (gel_x - gel_x.min())
    image = renderer._shade(depth_m)
    from scipy import ndimage

    height_m = ndimage.gaussian_filter(
        depth_m.astype(np.float32), renderer._blur_sigma_px, mode="nearest", truncate=3.0
    )
    gain = np.maximum(renderer._incidence(height_m, slope, 0.0), 0.0) / renderer._flat_shade
    expected = renderer._ambient_field + (renderer._led_field * gain) @ renderer._led_rgb
    inner = (slice(10, -10), slice(10, -10))  # the blur bends the ramp at the border
    np.testing.assert_allclose(image[inner], expected[inner], atol=0.05)
