"""Tests for the marker tracker: detection, the rest grid, streamed tracking, lost dots."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from estimation.geometry.se3 import pose_from_rotvec
from tacgraph_gym.tactile.markers import (
    MarkerTracker,
    MarkerTrackerConfig,
    MarkerTrackingError,
    detect_markers,
    rest_markers,
)
from tacgraph_gym.tactile.pad import GelPadConfig, PadRenderer

GRID = (7, 9)
SHAPE = (120, 160)
PITCH_PX = 17.8


def _rest_grid() -> np.ndarray:
    """The default pad's rest markers, row-major (u, v) px."""
    v = (np.arange(GRID[0]) + 0.5) * SHAPE[0] / GRID[0] - 0.5
    u = (np.arange(GRID[1]) + 0.5) * SHAPE[1] / GRID[1] - 0.5
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu.ravel(), vv.ravel()], axis=1)


def _image(centres_px: np.ndarray, rng: np.random.Generator, noise: float = 1.5) -> np.ndarray:
    """A grey-lit gel with anti-aliased dark dots of radius 2.7 px at ``centres_px``."""
    rows, cols = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]]
    light = 150.0 + 40.0 * cols / SHAPE[1]  # a gradient, as the LEDs give
    cover = np.zeros(SHAPE)
    for u, v in centres_px:
        distance = np.hypot(cols - u, rows - v)
        cover = np.maximum(cover, np.clip(2.7 + 0.5 - distance, 0.0, 1.0))
    gray = light * (1 - 0.9 * cover) + 0.9 * cover * 40.0
    gray = gray + noise * rng.standard_normal(SHAPE)
    return np.repeat(np.clip(np.rint(gray), 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def _shear(rest: np.ndarray, peak_px: float) -> np.ndarray:
    """A smooth field: ``peak_px`` along +u at the pad's centre, fading with a 25 px radius."""
    centre = np.array([80.0, 60.0])
    weight = np.exp(-((np.linalg.norm(rest - centre, axis=1) / 25.0) ** 2))
    return np.column_stack([peak_px * weight, 0.3 * peak_px * weight])


def test_dots_are_found_to_a_tenth_of_a_pixel_in_the_median():
    rng = np.random.default_rng(0)
    centres = _rest_grid() + rng.uniform(-0.5, 0.5, (63, 2))
    found = detect_markers(_image(centres, rng))
    assert len(found) == 63
    distance = np.linalg.norm(found[:, None] - centres[None], axis=2).min(axis=1)
    assert np.median(distance) < 0.1 and distance.max() < 0.25


def test_the_closing_background_and_centroids_are_scipys_to_a_micro_pixel():
    """OpenCV does the detector's image work; scipy.ndimage's definitions are the reference."""
    from scipy import ndimage

    from tacgraph_gym.tactile.markers import _disk

    rng = np.random.default_rng(4)
    image = _image(_rest_grid() + rng.uniform(-3, 3, (63, 2)), rng)
    config = MarkerTrackerConfig()
    gray = image.astype(np.float32).mean(axis=2)
    half = int(np.ceil(config.dot_radius_px + 1.0))
    closed = ndimage.grey_closing(gray, footprint=_disk(half).astype(bool), mode="nearest")
    background = ndimage.gaussian_filter(closed, config.background_sigma_px / 3, mode="nearest")
    darkness = np.clip(background - gray, 0.0, None)
    depth = np.maximum(background - np.percentile(gray, 0.5), config.min_darkness)
    mask = (darkness > config.min_darkness) & (darkness > config.min_contrast * depth)
    labels, count = ndimage.label(mask)
    index = np.arange(1, count + 1)
    areas = ndimage.sum_labels(mask, labels, index)
    dot_area = np.pi * config.dot_radius_px**2
    keep = (areas >= config.min_area_fraction * dot_area) & (areas <= 1.3 * dot_area)
    edge = np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])
    keep[np.unique(edge[edge > 0]) - 1] = False
    expected = np.asarray(ndimage.center_of_mass(darkness, labels, index[keep]))[:, ::-1]
    found = detect_markers(image, config)
    assert found.shape == expected.shape and len(found) > 50
    np.testing.assert_allclose(found, expected, atol=1e-5)


def test_lost_markers_move_by_their_found_neighbours_median():
    from tacgraph_gym.tactile.markers import _found_neighbour_median, _grid_neighbours

    rng = np.random.default_rng(5)
    neighbours = _grid_neighbours(GRID)
    assert (neighbours[0] >= 0).sum() == 3 and (neighbours[10] >= 0).sum() == 8
    change = rng.normal(size=(63, 2))
    found = rng.random(63) < 0.5
    found[neighbours[20][neighbours[20] >= 0]] = False  # one marker with no found neighbour
    median = _found_neighbour_median(change, found, neighbours)
    for marker in range(63):
        near = neighbours[marker][neighbours[marker] >= 0]
        near = near[found[near]]
        expected = np.median(change[near], axis=0) if len(near) else np.zeros(2)
        np.testing.assert_array_equal(median[marker], expected)


def test_the_rest_grid_comes_back_in_grid_order():
    rng = np.random.default_rng(1)
    rest = rest_markers(_image(_rest_grid(), rng), GRID)
    np.testing.assert_allclose(rest, _rest_grid(), atol=0.2)


def test_dots_missing_from_the_rest_image_are_placed_on_the_fitted_grid():
    rng = np.random.default_rng(2)
    truth = _rest_grid() + [0.0, 12.0]  # the print sits 12 px low: its last row is off
    visible = truth[:, 1] < 119.0
    truth_seen = truth[visible]
    truth_seen = np.delete(truth_seen, 30, axis=0)  # and one dot in the middle is unprinted
    rest = rest_markers(_image(truth_seen, rng), GRID)
    assert rest.shape == (63, 2)
    np.testing.assert_allclose(rest, truth, atol=0.3)


def test_dots_the_edge_cuts_at_rest_take_their_place_on_the_grid():
    rng = np.random.default_rng(6)
    truth = _rest_grid() + [0.0, 7.5]  # the last row's discs reach past the image's edge
    last_row = slice(54, 63)
    assert (truth[last_row, 1] + 2.7 > 119.0).all() and (truth[last_row, 1] < 119.0).all()
    image = _image(truth, rng)
    centroids = detect_markers(image, keep_edge=True)
    cut = centroids[centroids[:, 1] > 110]
    assert len(cut) == 9 and np.median(truth[last_row, 1]) - np.median(cut[:, 1]) > 0.3
    rest = rest_markers(image, GRID)
    np.testing.assert_allclose(rest, truth, atol=0.3)
    np.testing.assert_allclose(rest[last_row], truth[last_row], atol=0.15)


def test_a_rest_image_with_too_few_dots_is_refused_with_the_count():
    rng = np.random.default_rng(2)
    with pytest.raises(MarkerTrackingError, match="20 marker dots where a 7 x 9 grid has 63"):
        rest_markers(_image(_rest_grid()[:20], rng), GRID)


def test_a_shear_of_a_whole_pitch_is_followed_through_a_stream():
    rng = np.random.default_rng(3)
    rest = _rest_grid()
    truth = _shear(rest, PITCH_PX)  # the centre dot lands on its neighbour's place
    stream = [_image(rest + k / 4 * truth, rng) for k in range(1, 5)]
    tracked = MarkerTracker(rest, GRID).track(stream)
    assert tracked.found.all()
    error = np.linalg.norm(tracked.shift_px - truth, axis=1)
    assert np.median(error) < 0.1 and error.max() < 0.3
    # From the rest image alone the same field is mismatched: the stream is what tracks it.
    alone = MarkerTracker(rest, GRID).track(stream[-1:])
    assert np.linalg.norm(alone.shift_px - truth, axis=1).max() > 3.0


def test_a_dot_that_stops_beyond_its_predictions_gate_is_still_found():
    """The centre dot moves 3 px, 4 px, then stops: its constant-velocity prediction lands
    4 px past it, beyond a 3.5 px gate, and its neighbours (which keep still) do not pull it
    back either; the second look from where it was last finds it, and no other dot is
    taken."""
    rng = np.random.default_rng(6)
    rest = _rest_grid()
    centre = 31
    path = [3.0, 7.0, 7.0]
    stream = []
    for u in path:
        moved = rest.copy()
        moved[centre, 0] += u
        stream.append(_image(moved, rng))
    tracker = MarkerTracker(rest, GRID, MarkerTrackerConfig(gate_px=3.5))
    tracked = tracker.track(stream)
    assert tracked.found.all()
    assert abs(tracked.shift_px[centre, 0] - 7.0) < 0.3
    assert np.abs(np.delete(tracked.shift_px, centre, axis=0)).max() < 0.3


def test_a_dot_pushed_off_the_image_is_lost_and_carried_by_its_neighbours():
    rng = np.random.default_rng(4)
    rest = _rest_grid()
    truth = np.zeros_like(rest)
    truth[:, 0] = -9.0  # the whole field slides 9 px left: the first column leaves the image
    stream = [_image(rest + k / 3 * truth, rng) for k in range(1, 4)]
    tracked = MarkerTracker(rest, GRID).track(stream)
    off = rest[:, 0] + truth[:, 0] < 0
    assert off.sum() == 7 and not tracked.found[off].any() and tracked.found[~off].all()
    # The lost dots keep moving with their found neighbours: within a pixel of the truth.
    assert np.abs(tracked.shift_px[off] - truth[off]).max() < 1.0


def test_two_dots_merged_into_one_blob_leave_one_of_them_lost():
    rng = np.random.default_rng(5)
    rest = _rest_grid()
    moved = rest.copy()
    moved[31] = moved[32] - [2.5, 0.0]  # dot 31 slides onto dot 32
    tracker = MarkerTracker(rest, GRID, MarkerTrackerConfig(gate_px=20.0))
    tracked = tracker.track([_image(rest + (moved - rest) * k / 5, rng) for k in range(1, 6)])
    assert tracked.found[[31, 32]].sum() == 1 and tracked.found.sum() == 62
    # The one found is the merged blob's centre: between the two, 1.25 px from each.
    which = 31 if tracked.found[31] else 32
    assert np.linalg.norm(rest[which] + tracked.shift_px[which] - moved[which]) < 1.5


def test_the_tracker_reads_the_renderer_to_within_its_truth():
    """On the pad renderer's own images: a sheared press, streamed, against its true field."""
    renderer = PadRenderer(trimesh.creation.cylinder(radius=0.01, height=0.04, sections=128))
    grid = renderer.config.marker_grid
    rest = rest_markers(renderer.background_rgb("left"), grid)
    np.testing.assert_allclose(rest, renderer._marker_rest_px, atol=0.2)
    gripper_T_rest = np.eye(4)
    gap = 0.02 - 2 * 0.001  # each gel pressed 1 mm
    rng = np.random.default_rng(6)
    in_hand = pose_from_rotvec([0.0, 0.1, 0.0], [0.0015, 0.0, 0.001])
    stream = []
    for k in range(1, 4):
        partial = pose_from_rotvec([0.0, 0.1 * k / 3, 0.0], [0.0015 * k / 3, 0.0, 0.001 * k / 3])
        left, _ = renderer.render(partial @ gripper_T_rest, partial, gap, rng)
        stream.append(left.rgb)
    truth, _ = renderer.render(in_hand @ gripper_T_rest, in_hand, gap, rng)
    assert np.linalg.norm(truth.marker_shift_px, axis=1).max() > 8.0
    tracked = MarkerTracker(rest, grid).track(stream)
    error = np.linalg.norm(tracked.shift_px - truth.marker_shift_px, axis=1)
    where = truth.marker_rest_px + truth.marker_shift_px
    inside = ((where >= 3.0) & (where <= np.array([160, 120]) - 4.0)).all(axis=1)
    assert tracked.found[inside].mean() > 0.95
    assert np.median(error[tracked.found]) < 0.3


def test_a_mini_sized_pad_gets_scaled_settings():
    mini = GelPadConfig.gelsight_mini()
    assert mini.resolution_px == (240, 320) and mini.frame_rate_hz == 25.0
    config = MarkerTrackerConfig.for_pad(mini.marker_radius_px)
    assert config.dot_radius_px == pytest.approx(0.0004 / (0.0186 / 320))
    assert config.gate_px > MarkerTrackerConfig().gate_px
    renderer = PadRenderer(trimesh.creation.box((0.01, 0.01, 0.01)), mini)
    rest = rest_markers(renderer.background_rgb("left"), mini.marker_grid, config)
    np.testing.assert_allclose(rest, renderer._marker_rest_px, atol=0.2)


@pytest.mark.parametrize(
    ("image", "match"),
    [
        (np.zeros((10, 10)), r"\(H, W, 3\) image"),
        (np.full((10, 10, 3), np.nan), "finite"),
    ],
)
def test_bad_images_are_refused_and_the_tracker_is_unchanged(image, match):
    tracker = MarkerTracker(_rest_grid(), GRID)
    before = tracker.shift_px.copy()
    with pytest.raises(ValueError, match=match):
        tracker.update(image)
    np.testing.assert_array_equal(tracker.shift_px, before)


def test_a_rest_grid_of_the_wrong_size_is_refused():
    with pytest.raises(ValueError, match=r"\(63, 2\) finite px"):
        MarkerTracker(np.zeros((62, 2)), GRID)
    with pytest.raises(ValueError, match="at least one frame"):
        MarkerTracker(_rest_grid(), GRID).track([])
