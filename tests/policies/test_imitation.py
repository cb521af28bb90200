"""Behaviour cloning from the hindsight search: the data, the fit, the CLI, the fine-tune."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

from estimation.tacgraph.config import TacGraphConfig
from policies.cli import main
from policies.imitation import (
    COMMIT_ACTION,
    Demonstrations,
    ImitationConfig,
    behaviour_cloning,
    collect_demonstrations,
)
from policies.scripted import make_policy

FAST = {"object": "wrench", "estimator_kwargs": {"config": TacGraphConfig(particles=1)}}


@pytest.fixture(scope="module")
def scripted_states():
    """Real env observations after 0, 1 and 2 pokes of four grasps, labelled as the paper's
    protocol acts: poke k next, or insert when the budget is spent."""
    env = gym.make("TacGraph/PegInsertionDiscrete-v0", score_steps=False, **FAST)
    rows = []
    for seed in range(4):
        observation, _ = env.reset(seed=seed)
        for action in (0, 1, 2):
            rows.append((observation, action))
            observation, _, terminated, _, _ = env.step(action)
            if terminated:
                break
    observations = {key: np.stack([row[0][key] for row in rows]) for key in rows[0][0]}
    actions = np.array([row[1] for row in rows])
    yield env, Demonstrations(observations, actions, np.repeat(np.arange(4), 3)[: len(rows)],
                              np.full(len(rows), 3), np.ones(4, bool))  # fmt: skip
    env.close()


def test_cloning_a_fixed_teacher_reproduces_its_choices(scripted_states):
    env, demonstrations = scripted_states
    config = ImitationConfig(epochs=150, hidden=(32, 32))
    model, curve = behaviour_cloning(demonstrations, config, env)
    assert curve["train_accuracy"][-1] == 1.0 and curve["train_loss"][-1] < curve["train_loss"][0]
    for index, action in enumerate(demonstrations.actions):
        observation = {key: value[index] for key, value in demonstrations.observations.items()}
        assert int(model.predict(observation, deterministic=True)[0]) == action


def test_demonstrations_round_trip_without_pickles(scripted_states, tmp_path):
    _, demonstrations = scripted_states
    demonstrations.save(tmp_path / "demo.npz")
    loaded = Demonstrations.load(tmp_path / "demo.npz")
    np.testing.assert_array_equal(loaded.actions, demonstrations.actions)
    assert set(loaded.observations) == set(demonstrations.observations)


def test_the_hindsight_search_labels_each_budgets_decisions():
    config = ImitationConfig(objects=("cylinder",), grasps=1, budgets=(1,), particles=1)
    demonstrations = collect_demonstrations(config, progress=False)
    # Budget 1: one decision at t = 0 with one poke left, a canonical poke or insert.
    assert len(demonstrations.actions) == 1 and 0 <= demonstrations.actions[0] <= COMMIT_ACTION
    assert demonstrations.observations["pokes_left"][0, 0] == 1.0
    assert demonstrations.observations["pokes_used"][0, 0] == 0.0


@pytest.mark.slow
def test_train_bc_then_evaluate_and_fine_tune_it(tmp_path, capsys):
    out = tmp_path / "bc"
    argv = ["train", "--algo", "bc", "--object", "cylinder", "--grasps", "1"]
    assert main([*argv, "--particles", "1", "--out", str(out), "--quiet"]) == 0
    assert "behaviour cloning on" in capsys.readouterr().out
    for name in ("model.zip", "demonstrations.npz", "config.json", "learning_curve.png"):
        assert (out / name).is_file()
    policy = make_policy(f"ppo:{out / 'model.zip'}")  # the discrete model evaluates
    assert policy.name.startswith("ppo:")
    tuned = tmp_path / "ppo"
    argv = ["train", "--algo", "ppo", "--discrete", "--init", str(out / "model.zip")]
    argv += ["--timesteps", "8", "--n-envs", "1", "--object", "cylinder", "--particles", "1"]
    assert main([*argv, "--eval-episodes", "1", "--out", str(tuned), "--quiet"]) == 0
    assert json.loads((tuned / "config.json").read_text())["init"] == str(out / "model.zip")


def test_the_numpy_actor_acts_as_sb3s_predict(scripted_states):
    from stable_baselines3 import PPO

    from policies.learned import DiscreteActor

    env, _ = scripted_states
    model = PPO("MultiInputPolicy", env, seed=3, device="cpu", policy_kwargs={"net_arch": [16]})
    actor = DiscreteActor.of(model.policy)
    assert actor is not None
    env.observation_space.seed(0)
    for _ in range(200):
        observation = env.observation_space.sample()
        assert actor.act(observation) == int(model.predict(observation, deterministic=True)[0])
