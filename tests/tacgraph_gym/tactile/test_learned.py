"""The ``learned`` tactile source on real frames, and the env running with it."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.interface import Observation
from estimation.validate import check_rigid_transform
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.sim.world import TactileWorld, WorldConfig
from tacgraph_gym.tactile.source import make_tactile_source


@pytest.fixture(scope="module")
def wrench_frames():
    """A test object the models never trained on: its rest frame and the paper's pokes."""
    with TactileWorld(WorldConfig(object="wrench")) as world:
        frames = [world.reset(seed=4242)] + [world.poke(poke) for poke in PAPER_POKES]
    assert not frames[0].in_contact and all(frame.in_contact for frame in frames[1:])
    yield frames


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


def test_tracked_markers_read_through_the_stream_match_the_renderers():
    """With a streaming world the tracked source's marker fields are the renderer's to a
    fraction of a pixel, and its estimates follow."""
    from tacgraph_gym.tactile.learned import LearnedSourceConfig, LearnedTactileSource

    with TactileWorld(WorldConfig(object="wrench", pad_stream_frames=3)) as world:
        frames = [world.reset(seed=4242)] + [world.poke(poke) for poke in PAPER_POKES]
    assert all(len(frame.left.stream_rgb) == 2 for frame in frames[1:])
    assert frames[0].left.stream_rgb == ()
    tracked = LearnedTactileSource(LearnedSourceConfig(marker_field="tracked"))
    renderer = LearnedTactileSource()
    for frame in frames:
        fields = tracked.marker_fields(frame)
        for field, pad in zip(fields, (frame.left, frame.right), strict=True):
            error = np.linalg.norm(field - pad.marker_shift_px, axis=1)
            assert np.median(error) < 0.3
        a, b = tracked.predict(frame), renderer.predict(frame)
        assert np.abs(a.in_hand[:3] - b.in_hand[:3]).max() < 5e-4  # m


def test_the_stream_leaves_the_observed_images_as_they_were():
    with TactileWorld(WorldConfig(object="cylinder")) as plain:
        a = [plain.reset(seed=7), plain.poke(PAPER_POKES[0])]
    with TactileWorld(WorldConfig(object="cylinder", pad_stream_frames=4)) as streaming:
        b = [streaming.reset(seed=7), streaming.poke(PAPER_POKES[0])]
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.left.rgb, y.left.rgb) and np.array_equal(x.right.rgb, y.right.rgb)
    assert len(b[1].right.stream_rgb) == 3


def test_a_bad_marker_field_is_refused():
    from tacgraph_gym.tactile.learned import LearnedSourceConfig

    with pytest.raises(ValueError, match="marker_field"):
        LearnedSourceConfig(marker_field="truth")


def test_the_env_streams_pad_images_for_a_tracked_source():
    import gymnasium as gym

    import tacgraph_gym  # noqa: F401  (registers the envs)
    from estimation.tacgraph.config import TacGraphConfig
    from tacgraph_gym.tactile.learned import LearnedSourceConfig

    env = gym.make(
        "TacGraph/PegInsertion-v0",
        object="cylinder",
        tactile="learned",
        tactile_kwargs={"config": LearnedSourceConfig(marker_field="tracked")},
        estimator_kwargs={"config": TacGraphConfig(particles=2)},
    )
    try:
        assert env.unwrapped.config.world_config().pad_stream_frames == 3
        env.reset(seed=0)
        poke = np.array([0.0, 0.0, 0.0, 0.0, -1.0], dtype=np.float32)  # a poke, not a commit
        observation, reward, *_ = env.step(poke)
        assert np.isfinite(reward) and env.observation_space.contains(observation)
    finally:
        env.close()


def test_the_env_gives_a_learned_source_the_worlds_own_sensors():
    from tacgraph_gym.envs.peg_insertion import PegInsertionConfig, _with_world_pads
    from tacgraph_gym.tactile.learned import LearnedSourceConfig
    from tacgraph_gym.tactile.sensors import SensorVariation

    pair = SensorVariation().draw_pair(np.random.default_rng(0))
    world = WorldConfig(pad=pair.left, right_pad=pair.right)
    kwargs = _with_world_pads(PegInsertionConfig(tactile="learned", world=world))
    assert kwargs["config"].pads == (pair.left, pair.right)
    other = LearnedSourceConfig(pad=pair.right)
    with pytest.raises(ValueError, match="pads differ from the world's"):
        _with_world_pads(
            PegInsertionConfig(tactile="learned", world=world, tactile_kwargs={"config": other})
        )


def test_a_sensors_own_rest_images_are_what_the_depth_model_subtracts(wrench_frames):
    from tacgraph_gym.tactile.learned import LearnedTactileSource, no_contact_image

    rest = no_contact_image()
    same = LearnedTactileSource(rest_rgb=(rest, rest))
    brighter = np.clip(rest.astype(int) + 12, 0, 255).astype(np.uint8)
    other = LearnedTactileSource(rest_rgb=(brighter, rest))
    frame = wrench_frames[1]
    np.testing.assert_array_equal(
        same.predict(frame).depth_m, LearnedTactileSource().predict(frame).depth_m
    )
    assert not np.array_equal(other.predict(frame).depth_m[0], same.predict(frame).depth_m[0])
    with pytest.raises(ValueError, match="two"):
        LearnedTactileSource(rest_rgb=(rest[:10], rest))
