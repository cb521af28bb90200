"""Frames of a test object that the tactile models never trained on."""

from __future__ import annotations

import pytest

from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.sim.world import TactileWorld, WorldConfig


@pytest.fixture(scope="session")
def wrench_frames():
    """A test object the models never trained on: its rest frame and the paper's pokes."""
    with TactileWorld(WorldConfig(object="wrench")) as world:
        frames = [world.reset(seed=4242)] + [world.poke(poke) for poke in PAPER_POKES]
    assert not frames[0].in_contact and all(frame.in_contact for frame in frames[1:])
    yield frames
