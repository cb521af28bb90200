"""The tactile models' weight files (clear errors for bad ones) and the shipped models."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from estimation.tactile import WEIGHT_FILES, WEIGHTS_DIR
from estimation.tactile.inputs import PadGeometry, pool_depth
from estimation.tactile.models import TactileModels, TactileWeightsError, load_model, save_model
from estimation.tactile.networks import DepthUNet, DepthUNetConfig
from tacgraph_gym.tactile.learned import LearnedTactileSource


def test_pooling_is_the_float_mean_rounded():
    from estimation.tactile.inputs import pool_rgb

    rng = np.random.default_rng(2)
    for pool, shape in [(2, (3, 2, 12, 16, 3)), (3, (9, 6, 3)), (20, (40, 20, 3))]:
        rgb = rng.integers(0, 256, shape, dtype=np.uint8)
        *lead, h, w, _ = shape
        blocks = rgb.reshape(*lead, h // pool, pool, w // pool, pool, 3)
        expected = np.rint(blocks.mean(axis=(-4, -2), dtype=np.float32)).astype(np.uint8)
        np.testing.assert_array_equal(pool_rgb(rgb, pool), expected)


def test_the_channels_last_inputs_are_the_channels_first_ones_moved():
    """Inference reads the depth model's inputs channels last; training, channels first."""
    from estimation.tactile.inputs import depth_inputs, depth_inputs_last

    rng = np.random.default_rng(5)
    rgb = rng.integers(0, 256, (3, 2, 6, 8, 3), dtype=np.uint8)
    for background in (rgb[0, 0], rgb[0]):  # one image for both pads, or each pad's own
        last = depth_inputs_last(rgb, background)
        assert last.shape == (3, 2, 6, 8, 6)
        np.testing.assert_array_equal(np.moveaxis(last, -1, -3), depth_inputs(rgb, background))


def test_the_frozen_depth_model_follows_its_weights():
    """Inference runs a traced copy of the depth model; a weight update must reach it."""
    models = TactileModels.load()
    h, w = models.geometry.pooled_px
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (2, 2, h, w, 3), dtype=np.uint8)
    background = rng.integers(0, 256, (2, h, w, 3), dtype=np.uint8)
    markers = int(np.prod(models.geometry.marker_grid))
    fields, gap = np.zeros((2, 2, markers, 2)), np.full(2, 0.03)
    from estimation.tactile.inputs import depth_inputs

    inputs = torch.from_numpy(depth_inputs(rgb, background).reshape(4, -1, h, w).copy())

    def eager_mm() -> np.ndarray:
        with torch.inference_mode():
            return models.depth(inputs).clamp_min(0.0).numpy().reshape(2, 2, h // 2, w // 2)

    before_m = models.predict_batch(rgb, background, fields, gap)[0]
    np.testing.assert_allclose(1e3 * before_m, eager_mm(), atol=1e-5)
    with torch.no_grad():
        models.depth.head.bias.add_(0.5)  # in place, as an optimiser's step
    depth_m = models.predict_batch(rgb, background, fields, gap)[0]
    np.testing.assert_allclose(1e3 * depth_m, eager_mm(), atol=1e-5)
    assert np.mean(depth_m - before_m) > 1e-4  # deeper everywhere, by the new bias


@pytest.fixture(scope="module")
def shipped():
    yield LearnedTactileSource()


def test_missing_truncated_and_mismatched_weights_are_clear_errors(tmp_path):
    geometry = PadGeometry()
    good = tmp_path / "depth.pt"
    save_model(good, "depth", DepthUNet(DepthUNetConfig(channels=(4, 8, 8))), geometry, {})
    model, loaded_geometry, _ = load_model(good, "depth")
    assert isinstance(model, DepthUNet) and loaded_geometry == geometry

    with pytest.raises(TactileWeightsError, match="not found.*tacgraph train-tactile"):
        load_model(tmp_path / "missing.pt", "depth")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(TactileWeightsError, match="truncated.pt.*unreadable"):
        load_model(truncated, "depth")
    with pytest.raises(TactileWeightsError, match="holds a 'depth' model, not the wrench"):
        load_model(good, "wrench")
    # The right kind, but weights of another shape than its config says.
    payload = torch.load(good, weights_only=True)
    payload["config"]["channels"] = [8, 8, 8]
    mismatched = tmp_path / "mismatched.pt"
    torch.save(payload, mismatched)
    with pytest.raises(TactileWeightsError, match="mismatched.pt do not match the DepthUNet"):
        load_model(mismatched, "depth")
    with pytest.raises(TactileWeightsError, match="depth.pt"):
        TactileModels.load(tmp_path / "nowhere")


def test_the_shipped_weights_are_small_and_load():
    sizes = {kind: (WEIGHTS_DIR / name).stat().st_size for kind, name in WEIGHT_FILES.items()}
    assert sum(sizes.values()) < 5e6
    models = TactileModels.load()
    assert models.geometry == PadGeometry()


def test_the_shipped_models_meet_a_loose_floor_on_an_unseen_object(shipped, wrench_frames):
    for frame in wrench_frames:
        prediction = shipped.predict(frame)
        for i, pad in enumerate((frame.left, frame.right)):
            truth = pool_depth(pad.depth_m, 4)
            contact = truth > 5e-5
            assert np.abs(prediction.depth_m[i] - truth)[contact].mean() < 1.5e-4
        if frame.t > 0:  # at rest the source reports no contact whatever the model says
            assert prediction.in_contact == frame.in_contact
        truth_T = frame.truth.in_hand_T
        assert np.linalg.norm(prediction.in_hand[:3] - truth_T[:3, 3]) < 4e-4
        assert np.linalg.norm(prediction.grasp_wrench[:3] - frame.truth.grasp_wrench[:3]) < 0.8
