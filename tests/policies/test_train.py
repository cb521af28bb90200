"""``tacgraph train`` on a tiny budget: checkpoints, resume, the saved model acts."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import tacgraph_gym  # noqa: F401  (registers the envs)
from policies.cli import main
from policies.train import (
    Evaluations,
    TrainConfig,
    latest_checkpoint,
    learning_curve_figure,
    run_title,
)


def test_train_writes_a_model_checkpoints_and_a_curve_then_resumes(tmp_path):
    from stable_baselines3 import PPO

    out = tmp_path / "run"
    argv = ["train", "--algo", "ppo", "--n-envs", "1", "--out", str(out), "--particles", "2"]
    argv += ["--checkpoint-every", "8", "--eval-every", "12", "--eval-episodes", "1"]
    assert main([*argv, "--timesteps", "16"]) == 0
    assert (out / "model.zip").exists() and (out / "config.json").exists()
    assert (out / "learning_curve.png").exists()
    assert latest_checkpoint(out)[1] == 16
    assert main([*argv, "--timesteps", "24", "--resume"]) == 0
    assert latest_checkpoint(out)[1] == 24

    # The checkpoint is an evaluation policy: --policies ppo:PATH.
    from policies.evaluation.config import EvaluationConfig
    from policies.evaluation.runner import run_evaluation

    result = run_evaluation(
        EvaluationConfig(objects=("wrench",), policies=(f"ppo:{out / 'model.zip'}",), episodes=1),
        progress=False,
    )
    (episode,) = result.episodes
    assert (
        episode.policy == f"ppo:{out / 'model.zip'}"
        and len(episode.steps) == len(episode.pokes) + 1
    )
    with pytest.raises(FileNotFoundError, match="tacgraph train"):
        EvaluationConfig(objects=("wrench",), policies=(f"ppo:{out / 'missing.zip'}",))

    model = PPO.load(out / "model.zip")
    env = gym.make("TacGraph/PegInsertion-v0", object="wrench")
    observation, _ = env.reset(seed=0)
    action, _ = model.predict(observation, deterministic=True)
    assert env.action_space.contains(action.astype(np.float32))
    env.close()


def test_the_curve_draws_the_return_band_and_the_success_rate():
    evaluations = Evaluations(
        timesteps=np.array([8, 16, 24]),
        results=np.array([[1.0, 3.0, 2.0], [4.0, 4.0, 1.0], [9.0, 7.0, 8.0]]),
        ep_lengths=np.full((3, 3), 4),
        successes=np.array([[False, False, True], [True, False, True], [True, True, True]]),
    )
    config = TrainConfig(algo="sac", object="meshes/peg.obj", timesteps=24)
    figure = learning_curve_figure(evaluations, run_title(config))
    returns, rate = figure.axes
    (mean,) = returns.get_lines()
    assert np.allclose(mean.get_ydata(), [2.0, 3.0, 8.0])
    assert "3 episodes per point" in mean.get_label()
    assert len(returns.collections) == 1  # the ± std band
    (success,) = rate.get_lines()
    assert np.allclose(success.get_ydata(), [1 / 3, 2 / 3, 1.0])
    assert "success" in success.get_label() and "3 episodes per point" in success.get_label()
    low, high = rate.get_ylim()
    assert low <= 0.0 and 1.0 <= high < 1.1
    assert figure.get_suptitle() == "SAC on TacGraph/PegInsertion-v0, peg, 24 steps"


def test_bad_training_requests_are_clear_errors(tmp_path, capsys):
    with pytest.raises(ValueError, match="algo"):
        TrainConfig(algo="alphazero")
    with pytest.raises(ValueError, match="timesteps"):
        TrainConfig(timesteps=0)
    code = main(["train", "--out", str(tmp_path / "none"), "--resume", "--timesteps", "8"])
    assert code == 2 and "no checkpoint" in capsys.readouterr().err
