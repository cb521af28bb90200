"""``tacgraph train`` on a tiny budget: what a run writes, its curve, resume, bad requests."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest

import tacgraph_gym  # noqa: F401  (registers the envs)
from policies.cli import main
from policies.train import (
    Evaluations,
    TrainConfig,
    _final_eval_callback,
    env_kwargs,
    interval_for,
    latest_checkpoint,
    learning_curve_figure,
    load_evaluations,
    run_title,
)

#: A run far shorter than the old fixed 1,000-step intervals, at the default intervals.
SHORT = ["train", "--algo", "ppo", "--n-envs", "1", "--particles", "2", "--eval-episodes", "1"]


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """A 16-step PPO run at the default intervals: its folder and the CLI's message."""
    out = tmp_path_factory.mktemp("train") / "run"
    message = io.StringIO()
    with contextlib.redirect_stdout(message):
        assert main([*SHORT, "--out", str(out), "--timesteps", "16", "--quiet"]) == 0
    return out, message.getvalue()


def _monitor_rows(out):
    return (out / "monitor" / "0.monitor.csv").read_text().splitlines()


def test_intervals_follow_the_budget_unless_given():
    assert TrainConfig(timesteps=16, n_envs=1).eval_interval == 2
    assert TrainConfig(timesteps=20_000, n_envs=2).checkpoint_interval == 2_000
    assert TrainConfig(timesteps=12_000, n_envs=2).eval_interval == 1_000
    assert interval_for(5, n_envs=4) == 4  # at least one step of every env
    assert interval_for(1_000, n_envs=3) == 99  # whole steps of every env
    assert TrainConfig(timesteps=16, checkpoint_every=8, n_envs=1).checkpoint_interval == 8
    assert TrainConfig(timesteps=16, eval_every=7, n_envs=2).eval_interval == 6
    for steps in (16, 64, 999, 20_000, 123_456):
        assert 6 <= steps / interval_for(steps, n_envs=1) <= 16  # about ten per run


def test_a_short_run_writes_checkpoints_evaluations_and_a_curve(short_run):
    out, message = short_run
    assert latest_checkpoint(out) == (out / "checkpoints" / "model_16_steps.zip", 16)
    assert len(list((out / "checkpoints").glob("model_*_steps.zip"))) == 8  # every 2 steps
    with np.load(out / "eval" / "evaluations.npz") as data:
        assert list(data["timesteps"]) == [0, 2, 4, 6, 8, 10, 12, 14, 16]  # 0: the start
        assert data["results"].shape == data["successes"].shape == (9, 1)
    assert (out / "learning_curve.png").read_bytes().startswith(b"\x89PNG")
    assert json.loads((out / "config.json").read_text())["timesteps"] == 16
    assert message.startswith("PPO on TacGraph/PegInsertion-v0, wrench, 16 steps: trained to step")
    for name in ("model.zip", "checkpoints/model_16_steps.zip", "eval/evaluations.npz"):
        assert str(out / name) in message and (out / name).exists()
    for name in ("best_model.zip", "learning_curve.png", "config.json", "monitor", "tb"):
        assert str(out / name) in message and (out / name).exists()
    assert "9 evaluations of 1 episode" in message and "8 checkpoints" in message


def test_the_trained_model_acts_and_is_an_evaluation_policy(short_run):
    from stable_baselines3 import PPO

    from policies.evaluation.config import EvaluationConfig
    from policies.evaluation.runner import run_evaluation

    out, _ = short_run
    model = PPO.load(out / "model.zip")
    env = gym.make("TacGraph/PegInsertion-v0", object="wrench")
    observation, _ = env.reset(seed=0)
    action, _ = model.predict(observation, deterministic=True)
    assert env.action_space.contains(action.astype(np.float32))
    env.close()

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


def test_resume_appends_to_the_monitor_log_and_keeps_the_evaluations(short_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(short_run[0], out)
    rows = _monitor_rows(out)
    earlier = load_evaluations(out / "eval" / "evaluations.npz")
    argv = [*SHORT, "--out", str(out), "--timesteps", "24", "--eval-every", "4", "--resume"]
    assert main([*argv, "--checkpoint-every", "4", "--quiet"]) == 0

    after = _monitor_rows(out)
    assert after[: len(rows)] == rows and len(after) > len(rows)  # earlier rows kept, new added
    assert sum(row.startswith("#") for row in after) == 1  # one header
    evaluations = load_evaluations(out / "eval" / "evaluations.npz")
    assert list(evaluations.timesteps) == [*earlier.timesteps, 20, 24]
    assert np.array_equal(evaluations.results[: len(earlier.timesteps)], earlier.results)
    assert evaluations.successes is not None and len(evaluations.successes) == 11
    assert latest_checkpoint(out)[1] == 24


def test_an_unusable_out_is_refused_before_training(tmp_path, monkeypatch, capsys):
    from stable_baselines3.common import env_util

    def no_training(*args, **kwargs):
        raise AssertionError("training started")

    monkeypatch.setattr(env_util, "make_vec_env", no_training)
    taken = tmp_path / "taken.txt"
    taken.write_text("not a run\n")
    for out in (taken, taken / "run"):
        assert main(["train", "--out", str(out), "--timesteps", "16"]) == 2
        error = capsys.readouterr().err
        assert str(taken) in error and ("is a file" in error or "cannot write" in error)
    assert taken.read_text() == "not a run\n"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_out_is_refused_before_training(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    assert main(["train", "--out", str(locked / "run"), "--timesteps", "16"]) == 2
    assert "cannot write" in capsys.readouterr().err


def test_bad_training_requests_are_clear_errors(tmp_path, capsys):
    with pytest.raises(ValueError, match="algo"):
        TrainConfig(algo="alphazero")
    with pytest.raises(ValueError, match="timesteps"):
        TrainConfig(timesteps=0)
    with pytest.raises(ValueError, match="eval_every"):
        TrainConfig(eval_every=0)
    code = main(["train", "--out", str(tmp_path / "none"), "--resume", "--timesteps", "8"])
    assert code == 2 and "no checkpoint" in capsys.readouterr().err

    # A resume continues the run as it began: another --n-envs is refused before training.
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "model_8_steps.zip").write_bytes(b"")
    config = TrainConfig(n_envs=1, out=str(run))
    (run / "config.json").write_text(json.dumps(dataclasses.asdict(config)))
    code = main(["train", "--out", str(run), "--n-envs", "2", "--resume", "--timesteps", "16"])
    assert code == 2 and "n_envs was 1, now 2" in capsys.readouterr().err
    code = main(["train", "--out", str(run), "--n-envs", "1", "--resume", "--env", "max_pokes=2"])
    assert code == 2 and "env was [], now [['max_pokes', 2]]" in capsys.readouterr().err


def test_every_evaluation_plays_the_same_grasps(tmp_path):
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import configure

    config = TrainConfig(n_envs=1, particles=2, eval_episodes=2, out=str(tmp_path))
    env = make_vec_env("TacGraph/PegInsertion-v0", n_envs=1, env_kwargs=env_kwargs(config))
    model = PPO("MultiInputPolicy", env, n_steps=8, batch_size=8, seed=0)
    model.set_logger(configure(None, []))
    callback = _final_eval_callback(config, tmp_path, env, None)
    callback.init_callback(model)
    callback._evaluate_now()
    env.reset()  # the env moves on, as training moves it, between evaluations
    callback._evaluate_now()
    first, second = callback.evaluations_results
    # The information term makes every grasp's return its own: equal returns, equal grasps.
    assert len(set(first)) == 2 and first == second
    env.close()


def test_env_fields_reach_the_training_env_and_bad_ones_are_refused(tmp_path, capsys):
    config = TrainConfig(env=(("max_pokes", 2), ("information_weight", 0)))
    kwargs = env_kwargs(config)
    assert kwargs["max_pokes"] == 2 and kwargs["information_weight"] == 0
    assert kwargs["object"] == config.object and kwargs["score_steps"] is False
    for env, match in [
        ((("max_poke", 2),), "not a PegInsertionConfig field.*max_pokes"),
        ((("object", "cylinder"),), "set by the run itself"),
        ((("max_pokes", -1),), "max_pokes"),
        ((("poke_cost", 1.0), ("poke_cost", 2.0)), "given twice"),
        ((("render_size_px", [4, 4]),), "a number, string"),
    ]:
        with pytest.raises(ValueError, match=match):
            TrainConfig(env=env)
    with pytest.raises(ValueError, match="demonstrates in the discrete env"):
        TrainConfig(algo="bc", env=(("clearance_mm", 2.0),))
    argv = ["train", "--out", str(tmp_path / "run"), "--timesteps", "8"]
    assert main([*argv, "--env", "max_pokes"]) == 2
    assert "FIELD=VALUE" in capsys.readouterr().err
    assert main([*argv, "--env", "clearance_mm=-2"]) == 2
    assert "clearance_mm" in capsys.readouterr().err and not (tmp_path / "run").exists()


@pytest.mark.slow
@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_checkpoints_and_the_run_resumes_to_its_end(tmp_path, stop):
    """SIGTERM or Ctrl-C mid-run: a checkpoint at that step, a clear line, then --resume."""
    out = tmp_path / "run"
    argv = [*SHORT, "--out", str(out), "--timesteps", "40", "--checkpoint-every", "1000",
            "--eval-every", "1000", "--quiet"]  # fmt: skip
    run = subprocess.Popen(
        [sys.executable, "-m", "policies.cli", *argv], stderr=subprocess.PIPE, text=True,
        start_new_session=True,  # a Ctrl-C reaches the whole group: the driver and its envs
    )  # fmt: skip
    monitor = out / "monitor" / "0.monitor.csv"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and run.poll() is None:
        if monitor.exists() and len(monitor.read_text().splitlines()) >= 3:
            break  # a finished episode
        time.sleep(0.1)
    os.killpg(run.pid, stop)
    _, error = run.communicate(timeout=120)
    assert run.returncode == 2, error
    assert f"stopped by {signal.Signals(stop).name} at step" in error and "--resume" in error
    (path, steps) = latest_checkpoint(out)
    assert 0 < steps < 40 and not (out / "model.zip").exists()
    rows = _monitor_rows(out)
    assert main([*argv, "--resume"]) == 0
    assert latest_checkpoint(out)[1] >= 40 and (out / "model.zip").exists()  # whole rollouts
    assert _monitor_rows(out)[: len(rows)] == rows


@pytest.mark.slow
def test_a_resumed_run_stays_close_to_an_uninterrupted_one(tmp_path):
    """The bound docs/envs-and-policies.md states: weights within 0.02 after the resume.

    The resumed run's envs start new episodes and its generators are seeded anew, so its
    rollouts differ from the uninterrupted run's after the checkpoint; the weights then drift
    by the few small updates made since.
    """
    from stable_baselines3 import PPO

    args = [*SHORT, "--checkpoint-every", "16", "--eval-every", "32", "--quiet"]
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert main([*args, "--out", str(whole), "--timesteps", "32"]) == 0
    assert main([*args, "--out", str(cut), "--timesteps", "16"]) == 0
    assert main([*args, "--out", str(cut), "--timesteps", "32", "--resume"]) == 0
    ours, theirs = (PPO.load(path / "model.zip").policy.state_dict() for path in (cut, whole))
    difference = max(float((ours[key] - theirs[key]).abs().max()) for key in theirs)
    at_checkpoint = PPO.load(whole / "checkpoints" / "model_16_steps.zip").policy.state_dict()
    resumed_from = PPO.load(cut / "checkpoints" / "model_16_steps.zip").policy.state_dict()
    assert all(torch_equal(at_checkpoint[k], resumed_from[k]) for k in at_checkpoint)
    print(f"largest weight difference after the resume: {difference:.2e}")
    assert 0 < difference < 0.02


def torch_equal(a, b) -> bool:
    return bool((a == b).all())
