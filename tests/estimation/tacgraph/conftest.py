"""Simulated paper-protocol episodes that the TacGraph tests run on."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.interface import Scene
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.sim.world import TactileWorld, WorldConfig
from tacgraph_gym.tactile.oracle import OracleNoiseConfig, OracleTactileSource

#: Oracle inputs without noise.
EXACT = OracleNoiseConfig(
    points_sigma_m=0.0,
    max_points_per_pad=400,
    displacement_sigma_m=0.0,
    displacement_sigma_rad=0.0,
    force_sigma_n=0.0,
    torque_sigma_nm=0.0,
)


def _paper_episode(name: str, seed: int, noise: OracleNoiseConfig, vision: bool = False):
    """The scene, frames and observations of one episode: a grasp, then the paper's pokes."""
    with TactileWorld(WorldConfig(object=name, vision=vision)) as world:
        rng = np.random.default_rng(seed)
        source = OracleTactileSource(noise)
        frames = [world.reset(seed=seed)] + [world.poke(poke) for poke in PAPER_POKES]
        observations = [source.observe(frame, rng) for frame in frames]
        scene = Scene(world.object.mesh, world.environment.mesh)
    return scene, frames, observations


@pytest.fixture(scope="session")
def paper_episode():
    """``paper_episode(name, seed, noise)``: (scene, frames, observations) of an episode."""
    return _paper_episode


@pytest.fixture(scope="session")
def wrench_exact():
    """The wrench's episode 4 on noise-free oracle inputs."""
    return _paper_episode("wrench", 4, EXACT)
