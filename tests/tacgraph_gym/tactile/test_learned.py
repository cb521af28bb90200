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
