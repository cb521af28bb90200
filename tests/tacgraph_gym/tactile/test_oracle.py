"""The ``oracle`` tactile source: noise as configured, truth without noise, contact detection."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.sim.world import TactileWorld, WorldConfig
from tacgraph_gym.tactile.oracle import OracleNoiseConfig, OracleTactileSource

EXACT = OracleNoiseConfig(
    points_sigma_m=0.0,
    max_points_per_pad=10**9,
    displacement_sigma_m=0.0,
    displacement_sigma_rad=0.0,
    force_sigma_n=0.0,
    torque_sigma_nm=0.0,
)


@pytest.fixture(scope="module")
def frames():
    """The rest grasp and the three paper pokes on one cylinder grasp."""
    with TactileWorld(WorldConfig(object="cylinder")) as world:
        frames = [world.reset(seed=3)] + [world.poke(poke) for poke in PAPER_POKES]
    assert not frames[0].in_contact and all(frame.in_contact for frame in frames[1:])
    yield frames


def _pad_points(frame) -> np.ndarray:
    return np.concatenate([frame.left.points_gripper, frame.right.points_gripper])


def test_zero_noise_returns_the_truth_exactly(frames):
    source = OracleTactileSource(EXACT)
    for frame in frames:
        observation = source.observe(frame, np.random.default_rng(0))
        truth = frame.truth
        expected_T = np.eye(4) if frame.t == 0 else truth.in_hand_T
        assert np.array_equal(observation.in_hand_T, expected_T)
        assert np.array_equal(observation.grasp_wrench, truth.grasp_wrench)
        assert np.array_equal(observation.points_gripper, _pad_points(frame))
        assert np.array_equal(observation.world_T_gripper, frame.world_T_gripper)
        assert observation.gripper_gap_m == frame.gripper_gap_m
        assert observation.vision_points_world is frame.vision_points_world
        force_n = np.linalg.norm(truth.grasp_wrench[:3])
        assert observation.in_contact == (force_n > EXACT.contact_threshold_n)


def test_the_rest_grasp_is_never_in_contact_whatever_the_noise(frames):
    loud = OracleTactileSource(OracleNoiseConfig(force_sigma_n=100.0, displacement_sigma_m=1.0))
    for seed in range(20):
        observation = loud.observe(frames[0], np.random.default_rng(seed))
        assert not observation.in_contact
        assert np.array_equal(observation.in_hand_T, np.eye(4))
        assert np.array_equal(observation.grasp_wrench, np.zeros(6))


def test_noise_statistics_match_the_config(frames):
    config = OracleNoiseConfig()
    source = OracleTactileSource(config)
    frame = frames[1]
    truth = frame.truth
    rng = np.random.default_rng(12)
    wrench, shift, rotvec = [], [], []
    for _ in range(400):
        observation = source.observe(frame, rng)
        wrench.append(observation.grasp_wrench - truth.grasp_wrench)
        shift.append(observation.in_hand_T[:3, 3] - truth.in_hand_T[:3, 3])
        noise_R = observation.in_hand_T[:3, :3] @ truth.in_hand_T[:3, :3].T
        rotvec.append(Rotation.from_matrix(noise_R).as_rotvec())
    wrench, shift, rotvec = np.array(wrench), np.array(shift), np.array(rotvec)
    expected = {
        "force": (wrench[:, :3], config.force_sigma_n),
        "torque": (wrench[:, 3:], config.torque_sigma_nm),
        "translation": (shift, config.displacement_sigma_m),
        "rotation": (rotvec, config.displacement_sigma_rad),
    }
    for name, (samples, sigma) in expected.items():
        std = samples.std(axis=0)
        assert np.all(np.abs(std / sigma - 1.0) < 0.2), (name, std, sigma)
        assert np.all(np.abs(samples.mean(axis=0)) < 0.2 * sigma), name

    every_point = dataclasses.replace(config, max_points_per_pad=10**9)
    observation = OracleTactileSource(every_point).observe(frame, rng)
    point_noise = observation.points_gripper - _pad_points(frame)
    assert np.all(np.abs(point_noise.std(axis=0) / config.points_sigma_m - 1.0) < 0.2)


def test_each_pad_is_subsampled_to_the_configured_count(frames):
    frame = frames[2]
    config = dataclasses.replace(EXACT, max_points_per_pad=50)
    observation = OracleTactileSource(config).observe(frame, np.random.default_rng(1))
    left, right = observation.points_gripper[:50], observation.points_gripper[50:]
    assert len(observation.points_gripper) == 100
    for subset, pad in ((left, frame.left), (right, frame.right)):
        assert len(np.unique(subset, axis=0)) == 50  # without replacement
        rows = {tuple(point) for point in pad.points_gripper}
        assert all(tuple(point) in rows for point in subset)  # noise-free: the pad's own points


def test_contact_detection_follows_the_threshold(frames):
    frame = frames[1]
    force_n = np.linalg.norm(frame.truth.grasp_wrench[:3])
    for threshold_n, expected in ((0.5 * force_n, True), (1.5 * force_n, False)):
        config = dataclasses.replace(EXACT, contact_threshold_n=threshold_n)
        observation = OracleTactileSource(config).observe(frame, np.random.default_rng(0))
        assert observation.in_contact is expected
    # With force noise, detection is decided by the *measured* force.
    noisy = OracleTactileSource(OracleNoiseConfig(force_sigma_n=0.5, contact_threshold_n=force_n))
    rng = np.random.default_rng(5)
    for _ in range(50):
        observation = noisy.observe(frame, rng)
        measured_n = np.linalg.norm(observation.grasp_wrench[:3])
        assert observation.in_contact == (measured_n > force_n)


def test_same_generator_seed_same_observation(frames):
    source = OracleTactileSource()
    frame = frames[3]
    first = source.observe(frame, np.random.default_rng(7))
    again = source.observe(frame, np.random.default_rng(7))
    other = source.observe(frame, np.random.default_rng(8))
    for name in ("points_gripper", "in_hand_T", "grasp_wrench"):
        assert np.array_equal(getattr(first, name), getattr(again, name))
        assert not np.array_equal(getattr(first, name), getattr(other, name))


def test_one_sigma_does_not_change_the_other_noises(frames):
    frame = frames[1]
    base = OracleTactileSource().observe(frame, np.random.default_rng(3))
    louder = OracleTactileSource(OracleNoiseConfig(force_sigma_n=0.3))
    changed = louder.observe(frame, np.random.default_rng(3))
    assert np.array_equal(base.in_hand_T, changed.in_hand_T)
    assert np.array_equal(base.points_gripper, changed.points_gripper)
    assert np.array_equal(base.grasp_wrench[3:], changed.grasp_wrench[3:])
    assert not np.array_equal(base.grasp_wrench[:3], changed.grasp_wrench[:3])


@pytest.mark.parametrize(
    "field, value",
    [
        ("points_sigma_m", -1e-4),
        ("force_sigma_n", float("nan")),
        ("torque_sigma_nm", float("inf")),
        ("displacement_sigma_rad", -0.1),
        ("contact_threshold_n", -0.5),
        ("max_points_per_pad", 0),
        ("max_points_per_pad", 2.5),
        ("displacement_sigma_m", "1e-4"),
    ],
)
def test_bad_configs_are_refused(field, value):
    with pytest.raises(ValueError, match=field):
        OracleNoiseConfig(**{field: value})


def test_a_config_that_is_not_one_is_refused():
    with pytest.raises(TypeError, match="OracleNoiseConfig"):
        OracleTactileSource({"force_sigma_n": 0.1})
