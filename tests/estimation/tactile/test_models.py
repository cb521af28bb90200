"""The tactile models: data, training, weights, the shipped models' accuracy, the learned source."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from estimation.interface import Observation
from estimation.tactile.models import (
    WEIGHT_FILES,
    WEIGHTS_DIR,
    DepthUNet,
    DepthUNetConfig,
    MarkerNet,
    MarkerNetConfig,
    PadGeometry,
    TactileModels,
    TactileWeightsError,
    load_model,
    pool_depth,
    save_model,
)
from estimation.tactile.training import TactileTrainConfig, load_shards, train_tactile
from estimation.validate import check_rigid_transform
from policies.cli import main
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.sim.world import TactileWorld, WorldConfig
from tacgraph_gym.tactile.data import TactileDataConfig, make_tactile_data
from tacgraph_gym.tactile.learned import LearnedTactileSource
from tacgraph_gym.tactile.source import make_tactile_source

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


@pytest.fixture(scope="module")
def wrench_frames():
    """A test object the models never trained on: its rest frame and the paper's pokes."""
    with TactileWorld(WorldConfig(object="wrench")) as world:
        frames = [world.reset(seed=4242)] + [world.poke(poke) for poke in PAPER_POKES]
    assert not frames[0].in_contact and all(frame.in_contact for frame in frames[1:])
    yield frames


@pytest.fixture(scope="module")
def shipped():
    yield LearnedTactileSource()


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

    # Resumable: a complete shard is kept as it is; a missing one is made again, identically.
    before = paths[1].read_bytes()
    kept = paths[0].stat().st_mtime_ns
    paths[1].unlink()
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


def test_the_learned_source_gives_a_valid_observation_on_real_frames(wrench_frames):
    source = make_tactile_source("learned")
    assert source.name == "learned"
    rng = np.random.default_rng(0)
    rest = source.observe(wrench_frames[0], rng)
    assert np.array_equal(rest.in_hand_T, np.eye(4)) and not rest.in_contact
    assert np.array_equal(rest.grasp_wrench, np.zeros(6))
    for frame in wrench_frames:
        observation = source.observe(frame, rng)
        assert isinstance(observation, Observation)
        assert 0 < len(observation.points_gripper) <= 2 * source.config.max_points_per_pad
        check_rigid_transform("in_hand_T", observation.in_hand_T)
        assert observation.gripper_gap_m == frame.gripper_gap_m
        # The points lie in the gels: pressed at most the gel's thickness behind a surface.
        y = np.abs(observation.points_gripper[:, 1])
        assert np.all(y >= frame.gripper_gap_m / 2 - 1e-9)
        assert np.all(y <= frame.gripper_gap_m / 2 + 0.0045 + 1e-9)
    assert source.observe(wrench_frames[1], rng).in_contact


def test_eval_tactile_command_writes_every_metric(tmp_path):
    path = tmp_path / "eval.json"
    argv = ["eval-tactile", "--objects", "screwdriver", "--grasps", "1", "--json", str(path)]
    assert main([*argv, "--quiet"]) == 0
    result = json.loads(path.read_text())
    row = result["objects"]["screwdriver"]
    for key in (
        "depth_contact_mae_mm",
        "points_mae_mm",
        "translation_mae_mm",
        "rotation_mae_deg",
        "force_mae_n",
        "torque_mae_nmm",
        "contact_precision",
        "contact_recall",
        "contact_f1",
        "inference_ms_median",
    ):
        assert np.isfinite(row[key]) and row[key] >= 0, key
    assert set(result["goals"]) >= {"depth_contact_mae_mm", "contact_f1"}


def test_the_env_runs_with_the_learned_source():
    import gymnasium as gym

    import tacgraph_gym  # noqa: F401  (registers the envs)
    from estimation.tacgraph.config import TacGraphConfig

    env = gym.make(
        "TacGraph/PegInsertion-v0",
        object="cylinder",
        tactile="learned",
        estimator_kwargs={"config": TacGraphConfig(particles=2)},
    )
    try:
        observation, info = env.reset(seed=0)
        assert env.observation_space.contains(observation)
        observation, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert np.isfinite(reward) and env.observation_space.contains(observation)
    finally:
        env.close()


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
