"""Gymnasium's ``RecordVideo`` on the env: an MP4 of every step, the insertion included."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.wrappers import RecordVideo

import tacgraph_gym  # noqa: F401  (registers the envs)
from estimation.tacgraph.config import TacGraphConfig

pytest.importorskip("moviepy", reason='RecordVideo needs pip install -e ".[video]"')


def test_record_video_writes_a_playable_mp4_of_the_episode(tmp_path):
    from moviepy import VideoFileClip

    env = gym.make(
        "TacGraph/PegInsertionDiscrete-v0", object="wrench", tactile="oracle", max_pokes=2,
        estimator_kwargs={"config": TacGraphConfig(particles=2)}, render_mode="rgb_array",
    )  # fmt: skip
    env = RecordVideo(env, str(tmp_path / "videos"), episode_trigger=lambda episode: True)
    env.reset(seed=3)
    for action in (0, 1):
        _, _, terminated, _, _ = env.step(action)
    assert terminated
    env.close()
    (video,) = (tmp_path / "videos").glob("*.mp4")
    with VideoFileClip(str(video)) as clip:
        frames = list(clip.iter_frames())
    # The reset's frame and one per step, each the env's render.
    assert len(frames) >= 3 and frames[0].ndim == 3 and frames[0].shape[2] == 3
    assert np.std(frames[-1]) > 10  # a picture, not a blank frame
