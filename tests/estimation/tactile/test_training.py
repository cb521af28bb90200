"""The tactile models' data and training: tiny data, a tiny run, its weights loaded and run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from estimation.interface import Observation
from estimation.tactile import WEIGHT_FILES
from estimation.tactile.models import TactileModels
from estimation.tactile.networks import DepthUNetConfig, MarkerNet, MarkerNetConfig
from estimation.tactile.training import TactileTrainConfig, load_shards, train_tactile
from tacgraph_gym.tactile.data import TactileDataConfig, make_tactile_data
from tacgraph_gym.tactile.learned import LearnedTactileSource

TINY_DATA = TactileDataConfig(
    objects=("cylinder", "rectangle"),
    samples=8,
    shard_size=4,
    pokes_per_grasp=1,
    deltas_per_grasp=2,
)
TINY_TRAIN = TactileTrainConfig(
    depth_epochs=1,
    marker_epochs=2,
    max_steps=2,
    batch_size=4,
    val_fraction=0.3,
    threads=1,
    depth=DepthUNetConfig(channels=(4, 8, 8)),
    marker=MarkerNetConfig(conv_channels=4, hidden=16),
)


def test_tiny_data_train_load_predict_end_to_end(tmp_path, wrench_frames):
    data_dir, out = tmp_path / "data", tmp_path / "weights"
    paths = make_tactile_data(TINY_DATA, data_dir, progress=False)
    assert [p.name for p in paths] == ["shard_00000.npz", "shard_00001.npz"]
    data = load_shards(data_dir)
    assert data["rgb"].shape == (8, 2, 60, 80, 3) and data["rgb"].dtype == np.uint8
    assert data["depth_mm"].shape == (8, 2, 60, 80) and data["depth_mm"].dtype == np.float16
    assert set(np.unique(data["kind"])) <= {0, 1, 2} and 0 in data["kind"]
    rest = data["kind"] == 0
    assert not data["in_contact"][rest].any() and np.all(data["wrench"][rest] == 0)
    assert np.all(np.isfinite(data["in_hand"])) and np.all(np.isfinite(data["wrench"]))

    # Resumable: a complete shard is kept; a damaged one is named, then made again, identically.
    before = paths[1].read_bytes()
    kept = paths[0].stat().st_mtime_ns
    paths[1].write_bytes(before[: len(before) // 2])  # cut short, as a kill leaves it
    with pytest.raises(ValueError, match="shard_00001.npz is damaged.*make-tactile-data"):
        load_shards(data_dir)
    make_tactile_data(TINY_DATA, data_dir, progress=False)
    assert paths[0].stat().st_mtime_ns == kept
    with np.load(paths[1]) as again, np.load(_save_bytes(tmp_path, before)) as first:
        for name in ("rgb", "depth_mm", "marker_shift_px", "in_hand", "wrench"):
            assert np.array_equal(again[name], first[name]), name

    summary = train_tactile(data_dir, out, TINY_TRAIN, progress=False)
    assert set(summary["models"]) == {"depth", "displacement", "wrench"}
    for kind, row in summary["models"].items():
        assert row["steps"] >= 1 and (out / WEIGHT_FILES[kind]).is_file()
        assert (out / f"{kind}_log.csv").read_text().startswith("epoch,")
    assert json.loads((out / "summary.json").read_text()) == summary
    # A rerun resumes from the checkpoints and trains nothing more.
    again = train_tactile(data_dir, out, TINY_TRAIN, progress=False)
    assert again["models"]["depth"]["steps"] == summary["models"]["depth"]["steps"]

    source = LearnedTactileSource(models=TactileModels.load(out))
    frame = wrench_frames[1]
    prediction = source.predict(frame)
    assert prediction.depth_m.shape == (2, 30, 40) and np.all(prediction.depth_m >= 0)
    assert prediction.in_hand.shape == (6,) and prediction.grasp_wrench.shape == (6,)
    assert np.all(np.isfinite(prediction.in_hand)) and np.all(np.isfinite(prediction.grasp_wrench))
    assert isinstance(source.observe(frame, np.random.default_rng(0)), Observation)


def _save_bytes(tmp_path, content: bytes):
    path = tmp_path / "first.npz"
    path.write_bytes(content)
    return path


def test_marker_weight_decay_is_applied_and_checked(tmp_path):
    """The marker models train with AdamW at the configured decay (a decay-free run keeps
    Adam); a negative decay is refused."""
    from estimation.tactile.training import _Run

    model = MarkerNet(MarkerNetConfig(conv_channels=4, hidden=16))
    decayed = _Run("wrench", 2, model, 1e-3, TINY_TRAIN, tmp_path, decay=0.3)
    plain = _Run("depth", 0, model, 1e-3, TINY_TRAIN, tmp_path)
    assert isinstance(decayed.optimizer, torch.optim.AdamW)
    assert decayed.optimizer.param_groups[0]["weight_decay"] == 0.3
    assert type(plain.optimizer) is torch.optim.Adam
    with pytest.raises(ValueError, match="marker-weight-decay"):
        TactileTrainConfig(marker_weight_decay=-0.1)


@pytest.mark.slow
def test_a_run_killed_after_an_epoch_resumes_to_the_same_weights(tmp_path, monkeypatch):
    """Killed after the second epoch's checkpoint, the rerun writes the uninterrupted weights."""
    import dataclasses

    from estimation.tactile import training

    data_dir = tmp_path / "data"
    make_tactile_data(TINY_DATA, data_dir, progress=False)
    config = dataclasses.replace(TINY_TRAIN, marker_epochs=4, max_steps=None, patience=10)
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    train_tactile(data_dir, whole, config, progress=False)

    original, calls = training._Run.end_epoch, []

    def end_epoch_then_die(self, *args, **kwargs):
        result = original(self, *args, **kwargs)
        calls.append(self.checkpoint.name)
        if len(calls) == 3:  # the depth model's epoch, then two of the displacement model's
            raise KeyboardInterrupt("killed")
        return result

    monkeypatch.setattr(training._Run, "end_epoch", end_epoch_then_die)
    with pytest.raises(KeyboardInterrupt):
        train_tactile(data_dir, cut, config, progress=False)
    monkeypatch.setattr(training._Run, "end_epoch", original)
    train_tactile(data_dir, cut, config, progress=False)
    for name in WEIGHT_FILES.values():
        ours = torch.load(cut / name, weights_only=True)
        theirs = torch.load(whole / name, weights_only=True)
        ours, theirs = (state.get("state_dict", state) for state in (ours, theirs))
        for key, value in theirs.items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(ours[key], value), (name, key)


def test_tracked_markers_on_varied_sensors_train_and_keep_the_truth_beside(tmp_path):
    """Data made by two drawn sensor pairs with tracked markers: each shard stores its pair's
    rest images, the tracked field within a pixel of the renderer's, and training reads it."""
    config = TactileDataConfig(
        objects=("cylinder",),
        samples=6,
        shard_size=3,
        pokes_per_grasp=1,
        deltas_per_grasp=1,
        marker_field="tracked",
        sensors="varied",
    )
    data_dir = tmp_path / "data"
    make_tactile_data(config, data_dir, progress=False)
    with np.load(data_dir / "shard_00000.npz") as first, np.load(data_dir / "shard_00001.npz") as b:
        assert first["background"].shape == (2, 60, 80, 3)
        assert not np.array_equal(first["background"], b["background"])
        found = first["marker_found"]
        error = np.linalg.norm(first["marker_shift_px"] - first["marker_truth_px"], axis=-1)
        assert found.mean() > 0.9 and np.median(error[found]) < 0.3
    data = load_shards(data_dir)
    assert data["background"].shape == (2, 2, 60, 80, 3)
    assert list(data["background_index"]) == [0, 0, 0, 1, 1, 1]
    summary = train_tactile(data_dir, tmp_path / "weights", TINY_TRAIN, progress=False)
    assert summary["samples"] == 6


def test_streamed_images_do_not_change_a_shards_samples(tmp_path):
    """The delta motions' streams draw their own noise: one or three frames, the same data."""
    from dataclasses import replace

    config = TactileDataConfig(
        objects=("cylinder",),
        samples=3,
        shard_size=3,
        pokes_per_grasp=0,
        deltas_per_grasp=2,
        marker_field="tracked",
    )
    shards = {}
    for frames in (1, 3):
        folder = tmp_path / f"frames{frames}"
        make_tactile_data(replace(config, stream_frames=frames), folder, progress=False)
        with np.load(folder / "shard_00000.npz") as shard:
            shards[frames] = {name: shard[name] for name in ("rgb", "in_hand", "marker_truth_px")}
    for name, values in shards[1].items():
        np.testing.assert_array_equal(values, shards[3][name], err_msg=name)


def test_data_options_are_checked():
    with pytest.raises(ValueError, match="--marker-field"):
        TactileDataConfig(marker_field="optical")
    with pytest.raises(ValueError, match="--sensors"):
        TactileDataConfig(sensors="random")
