"""Simulated paper-protocol episodes on light oracle noise, and helpers to run a baseline."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.geometry.metrics import add_m, surface_points, symmetry_group
from estimation.interface import Scene
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.sim.world import TactileWorld, WorldConfig
from tacgraph_gym.tactile.oracle import OracleNoiseConfig, OracleTactileSource

# The mechanics tests run on light, fixed input noise (every sigma spelled out, so that the
# oracle's defaults, which follow the tactile models, do not move them): what they check is
# how each baseline works, not how it copes.
LIGHT_NOISE = OracleNoiseConfig(
    points_sigma_m=1e-4,
    max_points_per_pad=800,
    displacement_sigma_m=1e-4,
    displacement_sigma_rad=0.0035,
    force_sigma_n=0.1,
    torque_sigma_nm=0.002,
    contact_threshold_n=0.5,
)


def _episode(name: str, seed: int):
    """Frames and light-noise oracle observations of one paper-protocol episode."""
    with TactileWorld(WorldConfig(object=name)) as world:
        rng = np.random.default_rng(seed)
        source = OracleTactileSource(LIGHT_NOISE)
        frames = [world.reset(seed=seed)] + [world.poke(poke) for poke in PAPER_POKES]
        observations = [source.observe(frame, rng) for frame in frames]
        scene = Scene(world.object.mesh, world.environment.mesh)
    return scene, frames, observations


def _run(estimator, scene, observations, seed: int = 0):
    rng = np.random.default_rng(seed)
    estimates = [estimator.reset(scene, observations[0], rng)]
    return estimates + [estimator.update(observation) for observation in observations[1:]]


def _adds(scene, frames, estimates):
    points = surface_points(scene.object_mesh)
    symmetries = symmetry_group(scene.object_mesh)
    return [
        add_m(points, e.world_T_object, f.truth.world_T_object, symmetries)
        for e, f in zip(estimates, frames, strict=True)
    ]


@pytest.fixture(scope="session")
def episode():
    """``episode(name, seed)``: (scene, frames, observations) of a light-noise episode."""
    return _episode


@pytest.fixture(scope="session")
def run_estimator():
    """``run_estimator(estimator, scene, observations, seed=0)``: its estimate at every step."""
    return _run


@pytest.fixture(scope="session")
def step_adds():
    """``step_adds(scene, frames, estimates)``: the ADD, m, of each step's estimate."""
    return _adds


@pytest.fixture(scope="session")
def wrench():
    """The wrench's episode 1: (scene, frames, observations)."""
    return _episode("wrench", seed=1)
