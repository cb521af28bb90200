"""Bad input at every public entry point: a clear error, and the object still usable.

A table of (entry point, bad value, words the message must hold), run against one world,
one env and one estimator that must keep working after each refusal. The mesh cases write
their own broken files; a seeded generator draws the random bad actions.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import trimesh

import tacgraph_gym  # noqa: F401  (registers the envs)
from estimation.interface import Scene
from estimation.tacgraph.config import TacGraphConfig
from estimation.tacgraph.estimator import TacGraph
from tacgraph_gym.sim.objects import load_object
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.sim.pokes import Poke
from tacgraph_gym.sim.world import TactileWorld, WorldConfig
from tacgraph_gym.tactile.source import make_tactile_source


@pytest.fixture(scope="module")
def world():
    with TactileWorld(WorldConfig(object="wrench")) as world:
        world.reset(seed=0)
        yield world


@pytest.fixture(scope="module")
def env():
    with gym.make("TacGraph/PegInsertion-v0", object="wrench", tactile="oracle") as env:
        yield env


@pytest.mark.parametrize("seed", [-1, 2.5, "3", True, [1]])
def test_world_seeds(world, seed):
    before = world.poke(PAPER_POKES[0]).t
    with pytest.raises(ValueError, match="seed must be a non-negative integer"):
        world.reset(seed=seed)
    assert world.poke(PAPER_POKES[0]).t == before + 1  # the episode under way goes on


@pytest.mark.parametrize("spec", ["", "   ", None, 42])
def test_object_specs(spec):
    with pytest.raises(ValueError, match="WorldConfig.object"):
        WorldConfig(object=spec)


def test_an_insertion_from_a_pose_far_outside_the_hand(world):
    far = np.eye(4)
    far[:3, 3] = [1000.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="1e\\+03 m from the gripper"):
        world.insert(far)


@pytest.mark.parametrize(("force", "words"), [(1e6, "at most 20 N"), (-1.0, "positive")])
def test_poke_force_thresholds(force, words):
    with pytest.raises(ValueError, match=words):
        Poke(tilt_rad=0.1, azimuth_rad=0.0, target_xy_m=(0.0, 0.0), force_threshold_n=force)


def _broken_mesh(tmp_path, kind):
    box = trimesh.creation.box((0.02, 0.02, 0.06))
    if kind == "nan":
        vertices = box.vertices.copy()
        vertices[0, 0] = math.nan
        box = trimesh.Trimesh(vertices, box.faces, process=False)
    elif kind == "two pieces":
        other = box.copy()
        other.apply_translation([0.05, 0.0, 0.0])
        box = trimesh.util.concatenate([box, other])
    path = tmp_path / f"{kind.replace(' ', '_')}.stl"
    box.export(path)
    return path


@pytest.mark.parametrize(("kind", "words"), [("nan", "NaN or inf"), ("two pieces", "2 separate")])
def test_broken_meshes_are_named(tmp_path, kind, words):
    with pytest.raises(ValueError, match=words):
        load_object(_broken_mesh(tmp_path, kind))


@pytest.mark.parametrize(
    "action",
    ["0.1,0.2", np.array(["0.1"] * 5), [True, False, True, False, True],
     np.full(5, 0.1 + 0.2j), object()],
)  # fmt: skip
def test_env_actions_that_are_not_real_numbers(env, action):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="real numbers"):
        env.step(action)
    assert env.step(np.array([0, 0, 0, 0, 1.0], np.float32))[2]  # a commit still works


def test_random_out_of_range_actions_are_refused_and_change_nothing(env):
    rng = np.random.default_rng(7)
    env.reset(seed=0)
    for _ in range(20):
        action = rng.uniform(-5, 5, 5).astype(np.float32)
        action[rng.integers(5)] = 3.0  # at least one entry out of [-1, 1]
        with pytest.raises(ValueError, match=r"\[-1, 1\]"):
            env.step(action)
    assert env.unwrapped._episode.pokes_used == 0


def test_env_force_threshold_is_bounded():
    with pytest.raises(ValueError, match="poke_force_threshold_n must be at most"):
        gym.make("TacGraph/PegInsertion-v0", poke_force_threshold_n=1e6)


@pytest.fixture(scope="module")
def estimator_inputs(world):
    frame = world.reset(seed=3)
    observation = make_tactile_source("oracle").observe(frame, np.random.default_rng(0))
    scene = Scene(object_mesh=world.object.mesh, environment_mesh=world.environment.mesh)
    return scene, observation


def test_an_estimator_reset_needs_a_generator(estimator_inputs):
    scene, observation = estimator_inputs
    estimator = TacGraph(TacGraphConfig(particles=2))
    with pytest.raises(TypeError, match="numpy.random.Generator"):
        estimator.reset(scene, observation, None)
    assert estimator.reset(scene, observation, np.random.default_rng(0)).trusted


@pytest.mark.parametrize("how", ["shifted a metre", "scaled by 1e6"])
def test_an_estimate_far_outside_the_gripper_is_not_trusted(estimator_inputs, how):
    import dataclasses

    scene, observation = estimator_inputs
    points = observation.points_gripper
    points = points + [1.0, 0.0, 0.0] if how == "shifted a metre" else points * 1e6
    estimate = TacGraph(TacGraphConfig(particles=2)).reset(
        scene, dataclasses.replace(observation, points_gripper=points), np.random.default_rng(0)
    )
    far = np.linalg.norm(estimate.gripper_T_object_rest[:3, 3]) > 0.25
    assert not (far and estimate.trusted)


@pytest.mark.slow
def test_the_soak_holds_memory_files_and_values():
    """300 random-action episodes over every built-in object, then 50 create/close cycles."""
    from policies.soak import SoakConfig, run_soak

    result = run_soak(SoakConfig(episodes=300, cycles=50, seed=0))
    assert result.non_finite == 0 and result.steps >= 300
    assert result.growth_after_warm_up < 0.05
    assert result.fds.min() == result.fds.max()
    assert result.cycle_fds[1] == result.cycle_fds[0]
    assert result.cycle_rss_mb[1] < 1.05 * result.cycle_rss_mb[0]


def test_an_episode_does_not_insert_from_a_diverged_estimate():
    import dataclasses

    from tacgraph_gym.envs.episode import EpisodeRunner

    with TactileWorld(WorldConfig(object="wrench")) as world:
        runner = EpisodeRunner(world, make_tactile_source("oracle"), TacGraph(TacGraphConfig(2)))
        step = runner.reset(0, np.random.default_rng(0), np.random.default_rng(1))
        far = step.estimate.gripper_T_object_rest.copy()
        far[:3, 3] += [0.0, 0.0, 5.0]
        runner._estimate = dataclasses.replace(step.estimate, gripper_T_object_rest=far)
        result = runner.insert()
        assert not result.success and result.depth_m == 0.0


@pytest.mark.parametrize("name", ["oracle", "learned"])
def test_tactile_sources_name_a_bad_frame_or_generator(world, name):
    source = make_tactile_source(name)
    frame = world.reset(seed=5)
    with pytest.raises(TypeError, match="frame must be a tacgraph_gym.sim.world.Frame"):
        source.observe({"t": 0}, np.random.default_rng(0))
    with pytest.raises(TypeError, match="rng must be a numpy.random.Generator"):
        source.observe(frame, 0)
    assert source.observe(frame, np.random.default_rng(0)).points_gripper.shape[1] == 3
    with pytest.raises(ValueError, match="oracle"):
        make_tactile_source("gelsight")
