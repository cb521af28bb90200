"""The Gymnasium envs: both API checkers, determinism, episode flow, bounds, rewards, rendering."""

from __future__ import annotations

import functools
import math
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3 import PPO
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.torch_layers import NatureCNN
from stable_baselines3.common.vec_env import SubprocVecEnv

from estimation.geometry.se3 import make_pose
from estimation.interface import Estimate, Observation, Particle
from estimation.tacgraph.config import TacGraphConfig
from tacgraph_gym import ENV_IDS
from tacgraph_gym.envs.observation import estimate_observation
from tacgraph_gym.envs.peg_insertion import PegInsertionConfig
from tacgraph_gym.sim.overlay import (
    ESTIMATE_CONTACT_RGB,
    ESTIMATE_RGB,
    TRUTH_CONTACT_RGB,
    TRUTH_RGB,
)
from tacgraph_gym.sim.poke_catalogue import CANONICAL_POKES

# The wrench is the quickest object to estimate; K = 4 particles keeps updates at ~15 ms.
FAST = {"object": "wrench", "estimator_kwargs": {"config": TacGraphConfig(particles=4)}}
INSERT_INDEX = len(CANONICAL_POKES)


def is_discrete(env: gym.Env) -> bool:
    return isinstance(env.action_space, gym.spaces.Discrete)


def paper_poke(env: gym.Env):
    """The paper's first poke (20 deg tilt toward -x, onto the plate at (-15, 0) mm)."""
    if is_discrete(env):
        return 0
    return np.array([2 * 20 / 35 - 1, 1.0, -0.5, 0.0, -1.0], np.float32)


def random_poke(env: gym.Env, rng: np.random.Generator):
    if is_discrete(env):
        return int(rng.integers(INSERT_INDEX))
    return np.append(rng.uniform(-1, 1, 4), -1.0).astype(np.float32)


def commit(env: gym.Env):
    return INSERT_INDEX if is_discrete(env) else np.array([0, 0, 0, 0, 1], np.float32)


@pytest.fixture(scope="module", params=ENV_IDS)
def env_id(request):
    return request.param


@pytest.fixture(scope="module")
def env(env_id):
    env = gym.make(env_id, **FAST)
    yield env
    env.close()


# ----------------------------------------------------------------------------- registration
def test_ids_are_registered_without_importing_pybullet():
    assert set(ENV_IDS) == {"TacGraph/PegInsertion-v0", "TacGraph/PegInsertionDiscrete-v0"}
    for env_id in ENV_IDS:
        assert gym.spec(env_id).entry_point.startswith("tacgraph_gym.envs.peg_insertion:")
    code = "import sys, tacgraph_gym; assert 'pybullet' not in sys.modules, 'pybullet imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_spec_records_the_config(env_id):
    with gym.make(env_id, max_pokes=2, **FAST) as env:
        assert env.spec.kwargs["max_pokes"] == 2 and env.spec.kwargs["object"] == "wrench"
        assert env.unwrapped.config.max_pokes == 2
        assert env.unwrapped.config.estimator_kwargs == FAST["estimator_kwargs"]
    config = PegInsertionConfig(object="wrench", poke_cost=0.5)
    with gym.make(env_id, config=config, max_pokes=1) as env:
        assert env.spec.kwargs["config"] == config
        assert env.unwrapped.config.poke_cost == 0.5 and env.unwrapped.config.max_pokes == 1


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"estimator": "nope"}, "tacgraph"),
        ({"tactile": "nope"}, "oracle"),
        ({"max_pokes": -1}, "max_pokes"),
        ({"max_pokes": 1.5}, "max_pokes"),
        ({"poke_cost": math.nan}, "poke_cost"),
        ({"estimator_kwargs": [1]}, "estimator_kwargs"),
    ],
)
def test_bad_config_is_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PegInsertionConfig(**kwargs)


def test_unknown_keywords_and_render_modes_are_refused(env_id):
    with pytest.raises(TypeError, match="particles"):
        gym.make(env_id, particles=4)
    with (
        pytest.warns(UserWarning, match="render_mode"),  # Gymnasium's, before the env's error
        pytest.raises(ValueError, match="render_mode"),
    ):
        gym.make(env_id, render_mode="human_only", **FAST)


# ----------------------------------------------------------------------------- API checkers
def test_gymnasium_check_env(env_id):
    with gym.make(env_id, tactile_images=True, **FAST) as env, warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails the test
        check_env(env.unwrapped)


def test_sb3_check_env(env_id):
    with gym.make(env_id, tactile_images=True, **FAST) as env, warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_check_env(env.unwrapped, warn=True)


def test_same_seed_and_actions_give_the_same_episode(env_id):
    """One env renders between steps and ran another episode first; the other does neither."""
    rng = np.random.default_rng(0)
    with (
        gym.make(env_id, render_mode="rgb_array", render_size_px=(120, 160), **FAST) as a,
        gym.make(env_id, **FAST) as b,
    ):
        actions = [random_poke(a, rng) for _ in range(2)] + [commit(a)]
        a.reset(seed=1)
        a.step(actions[0])
        runs = []
        for env in (a, b):
            observation, info = env.reset(seed=7)
            steps = [(observation, 0.0, info["add_mm"])]
            for action in actions:
                if env.render_mode:
                    env.render()
                observation, reward, _, _, info = env.step(action)
                steps.append((observation, reward, info["add_mm"]))
            runs.append(steps)
        for (obs_a, reward_a, add_a), (obs_b, reward_b, add_b) in zip(*runs, strict=True):
            assert obs_a.keys() == obs_b.keys()
            for key in obs_a:
                np.testing.assert_array_equal(obs_a[key], obs_b[key], err_msg=key)
            assert reward_a == reward_b and add_a == add_b
        other, _ = b.reset(seed=8)
        assert not np.array_equal(other["rest_translation_m"], runs[0][0][0]["rest_translation_m"])


# ----------------------------------------------------------------------------- episode flow
def test_close_twice_is_fine_and_a_closed_env_refuses_calls(env_id):
    env = gym.make(env_id, **FAST)
    env.reset(seed=0)
    env.close()
    env.close()
    with pytest.raises(RuntimeError, match="closed"):
        env.reset(seed=0)


def test_step_before_reset_and_after_the_end_is_refused(env_id):
    with gym.make(env_id, **FAST) as env:
        with pytest.raises(RuntimeError, match=r"call reset\(\)"):
            env.step(commit(env))
        env.reset(seed=0)
        assert env.step(commit(env))[2]
        with pytest.raises(RuntimeError, match=r"ended.*call reset\(\)"):
            env.step(commit(env))


@pytest.mark.parametrize("seed", [-1, 1.5, "3", True])
def test_a_bad_seed_is_refused_and_the_episode_goes_on(env, seed):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"seed.*non-negative integer or None"):
        env.reset(seed=seed)
    assert env.step(commit(env))[2]  # the episode under way is untouched
    env.reset(seed=1)  # and the env resets as usual


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_actions_are_refused(env, bad):
    env.reset(seed=0)
    action = bad if is_discrete(env) else np.array([0.0, bad, 0.0, 0.0, -1.0], np.float32)
    with pytest.raises(ValueError, match="finite|integer"):
        env.step(action)
    assert env.step(commit(env))[2]  # the refused action changed nothing


def test_actions_out_of_range_or_of_the_wrong_shape_are_refused(env):
    env.reset(seed=0)
    if is_discrete(env):
        bad_actions = [INSERT_INDEX + 1, -1, 2.5, [0, 1], "0"]
    else:
        bad_actions = [np.full(5, 1.5), np.zeros(4), np.zeros((1, 5)), "poke"]
    for action in bad_actions:
        with pytest.raises(ValueError):
            env.step(action)


def test_rollout_stays_in_the_space_and_rewards_add_up(env):
    rng = np.random.default_rng(3)
    observation, info = env.reset(seed=3)
    assert observation in env.observation_space
    assert info["pokes_used"] == 0 and info["contact_error_mm"] is None
    for step in range(1, 4):
        observation, reward, terminated, truncated, info = env.step(random_poke(env, rng))
        assert observation in env.observation_space, step
        terms = info["reward_terms"]
        assert set(terms) == {"information", "poke_cost", "success_bonus"}
        assert reward == pytest.approx(sum(terms.values()), abs=1e-12)
        assert terms["poke_cost"] == -env.unwrapped.config.poke_cost
        assert abs(terms["information"]) <= env.unwrapped.config.max_information_nats
        assert observation["pokes_used"][0] == step == info["pokes_used"]
        assert info["poke"] is not None and not truncated
        assert terminated == (step == 3)  # the default max_pokes = 3 inserts after the third
    assert set(info["insertion"]) == {"success", "max_force_n", "depth_m"}
    assert info["is_success"] == info["insertion"]["success"]
    assert terms["success_bonus"] == (10.0 if info["is_success"] else 0.0)


def test_info_carries_truth_and_the_estimators_errors(env):
    _, info = env.reset(seed=2)
    truth = info["truth"]
    assert truth["gripper_T_object_rest"].shape == (4, 4) and not truth["in_contact"]
    assert truth["contact_point_world"] is None and info["force_error_n"] is None
    _, _, _, _, info = env.step(paper_poke(env))
    assert info["truth"]["in_contact"] and info["truth"]["contact_force_world"].shape == (3,)
    assert 0.0 <= info["add_mm"] < 10.0  # the wrench is found within millimetres after a poke
    assert 0.0 <= info["contact_error_mm"] < 20.0 and 0.0 <= info["force_error_n"] < 2.0


def test_commit_inserts_and_ends_the_episode(env):
    env.reset(seed=4)
    observation, reward, terminated, truncated, info = env.step(commit(env))
    assert terminated and not truncated and info["poke"] is None
    assert info["reward_terms"]["poke_cost"] == 0.0 and info["reward_terms"]["information"] == 0
    assert observation["pokes_used"][0] == 0
    assert isinstance(info["insertion"]["success"], bool) and info["insertion"]["depth_m"] > -1
    assert reward == info["reward_terms"]["success_bonus"]


@pytest.mark.parametrize("max_pokes", [0, 1])
def test_max_pokes_ends_the_episode(env_id, max_pokes):
    with gym.make(env_id, max_pokes=max_pokes, **FAST) as env:
        env.reset(seed=5)
        observation, _, terminated, _, info = env.step(paper_poke(env))
        assert terminated and "insertion" in info
        assert observation["pokes_used"][0] == max_pokes
        assert (info["poke"] is None) == (max_pokes == 0)


def test_canonical_pokes_all_touch():
    with gym.make(ENV_IDS[1], max_pokes=len(CANONICAL_POKES), **FAST) as env:
        env.reset(seed=0)
        for index in range(len(CANONICAL_POKES)):
            observation, _, terminated, _, info = env.step(index)
            assert info["truth"]["in_contact"] and observation["in_contact"][0] == 1.0, index
        assert terminated


# ----------------------------------------------------------------------------- observation
def test_observations_are_clipped_into_the_space(env):
    """A wild estimate (far away, NaN covariance, huge forces) still gives a valid observation."""
    space = env.observation_space
    far = make_pose(translation_m=[5.0, -5.0, 0.01])
    estimate = Estimate(
        gripper_T_object_rest=far,
        world_T_object=far,
        contact_point_world=np.array([np.nan, 0.0, 0.0]),
        contact_force_world=np.array([1e4, -1e4, 0.0]),
        rest_covariance=np.full((6, 6), np.nan),
        particles=(Particle(far, 0.0, 0.5), Particle(np.eye(4), 1.0, 0.5)),
    )
    observation = Observation(
        world_T_gripper=np.eye(4),
        points_gripper=np.zeros((0, 3)),
        in_hand_T=np.eye(4),
        grasp_wrench=np.full(6, 1e3),
        in_contact=True,
        gripper_gap_m=0.01,
    )
    values = estimate_observation(estimate, observation, 99, space)
    values |= {key: space[key].sample() for key in space if key not in values}
    assert values in space
    np.testing.assert_array_equal(values["rest_translation_m"], np.float32([0.3, -0.3, 0.01]))
    np.testing.assert_array_equal(values["rest_log_variance"], np.full(6, 5.0, np.float32))
    np.testing.assert_array_equal(values["contact_force_n"], np.float32([50, -50, 0]))
    np.testing.assert_array_equal(values["contact_point_m"], np.zeros(3, np.float32))  # NaN
    np.testing.assert_array_equal(values["pokes_used"], np.float32([3]))  # max_pokes
    assert values["weight_entropy"][0] == 1.0 and values["particle_spread_m"][0] == 0.3


# ----------------------------------------------------------------------------- rendering
def _pixels(image: np.ndarray, rgb) -> int:
    """Pixels of exactly ``rgb``, outside the legend (its swatches are those colours too)."""
    height, width = image.shape[:2]
    scene = image.copy()
    scene[int(0.7 * height) :, int(0.65 * width) :] = 0
    return int(np.all(scene == np.asarray(rgb, np.uint8), axis=-1).sum())


def test_render_shows_the_estimate_beside_the_truth(env_id):
    with gym.make(env_id, render_mode="rgb_array", render_size_px=(240, 320), **FAST) as env:
        env.reset(seed=0)
        _, _, _, _, info = env.step(paper_poke(env))
        image = env.render()
        assert image.shape == (240, 320, 3) and image.dtype == np.uint8
        assert _pixels(image, ESTIMATE_RGB) > 50 and _pixels(image, TRUTH_RGB) > 50
        assert info["truth"]["in_contact"]
        assert _pixels(image, TRUTH_CONTACT_RGB) > 5 and _pixels(image, ESTIMATE_CONTACT_RGB) > 5
        _, _, _, _, info = env.step(commit(env))
        final = env.render()  # the end shows the insertion: the object over or in the hole
        assert final.shape == image.shape and not np.array_equal(final, image)
        np.testing.assert_array_equal(env.render(), final)  # and keeps showing it


def test_subproc_vec_env_runs(env_id):
    # "module:id" makes each worker import tacgraph_gym, which registers the ids.
    make = functools.partial(gym.make, f"tacgraph_gym:{env_id}", **FAST)
    vec_env = SubprocVecEnv([make, make])
    try:
        vec_env.seed(0)
        observation = vec_env.reset()
        assert observation["rest_translation_m"].shape == (2, 3)
        for _ in range(3):
            actions = np.stack([vec_env.action_space.sample() for _ in range(2)])
            observation, rewards, dones, infos = vec_env.step(actions)
            assert rewards.shape == (2,) and len(infos) == 2
            assert all(observation[key].shape[0] == 2 for key in observation)
    finally:
        vec_env.close()


def test_sb3_ppo_trains_on_the_tactile_images():
    with gym.make(ENV_IDS[0], tactile_images=True, **FAST) as env:
        model = PPO("MultiInputPolicy", env, n_steps=8, batch_size=8, n_epochs=1, seed=0)
        model.learn(8)
        extractors = model.policy.features_extractor.extractors
        assert isinstance(extractors["tactile_left"], NatureCNN)  # SB3 sees them as images
        assert model.num_timesteps == 8


def test_a_commit_needs_the_threshold_so_random_actions_rarely_commit():
    env = gym.make("TacGraph/PegInsertion-v0", **FAST)
    try:
        env.reset(seed=0)
        half = np.array([2 * 20 / 35 - 1, 1.0, -0.5, 0.0, 0.5], np.float32)
        _, _, terminated, _, info = env.step(half)  # above 0, below 0.8: a poke
        assert not terminated and info["poke"] is not None
        _, _, terminated, _, info = env.step(np.array([0, 0, 0, 0, 0.9], np.float32))
        assert terminated and info["poke"] is None
        env.action_space.seed(0)
        commits = np.mean([env.action_space.sample()[4] > 0.8 for _ in range(2000)])
        assert commits == pytest.approx(0.1, abs=0.03)
    finally:
        env.close()
    for bad in (1.0, -1.5, float("nan")):
        with pytest.raises(ValueError, match="commit_threshold"):
            PegInsertionConfig(commit_threshold=bad)


def test_the_clearance_sets_the_fixtures_hole():
    areas = {}
    for clearance_mm in (3.0, 1.0):
        env = gym.make("TacGraph/PegInsertionDiscrete-v0", clearance_mm=clearance_mm, **FAST)
        areas[clearance_mm] = env.unwrapped._world.fixture.hole_world.area
        env.close()
    section = gym.make("TacGraph/PegInsertionDiscrete-v0", **FAST)
    cross_section_m2 = section.unwrapped._world.object.cross_section.area
    section.close()
    # The hole is the cross-section grown by half the clearance: the extra area ~ perimeter * c / 2.
    assert cross_section_m2 < areas[1.0] < areas[3.0]
    with pytest.raises(ValueError, match="clearance_mm"):
        PegInsertionConfig(clearance_mm=0.0)


def test_without_per_step_scoring_only_the_last_step_has_errors():
    env = gym.make("TacGraph/PegInsertionDiscrete-v0", score_steps=False, **FAST)
    try:
        _, info = env.reset(seed=3)
        assert info["add_mm"] is None and info["truth"]["world_T_object"].shape == (4, 4)
        _, _, _, _, info = env.step(0)
        assert info["add_mm"] is None
        _, _, terminated, _, info = env.step(INSERT_INDEX)
        assert terminated and info["add_mm"] > 0.0
    finally:
        env.close()
    with pytest.raises(ValueError, match="score_steps"):
        PegInsertionConfig(score_steps="no")


def test_a_set_of_pegs_draws_one_each_reset_from_np_random():
    env = gym.make(
        "TacGraph/PegInsertionDiscrete-v0", object="procedural-test", score_steps=False, **{
            key: value for key, value in FAST.items() if key != "object"
        },
    )  # fmt: skip
    try:
        drawn = []
        for seed in (0, 1, 0):
            env.reset(seed=seed)
            drawn.append(env.unwrapped.object_name)
            _, _, terminated, _, info = env.step(INSERT_INDEX)
            assert terminated and isinstance(info["is_success"], bool)
        assert drawn[0] == drawn[2] and all(name.startswith("procedural-test-") for name in drawn)
    finally:
        env.close()
