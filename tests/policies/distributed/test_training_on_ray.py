"""Training on Ray: RayVecEnv's rollouts are the local vector env's, a dead actor is restarted,
``tacgraph train --backend ray`` writes a run, and bc's demonstrations run as Ray tasks."""

from __future__ import annotations

import json

import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import SubprocVecEnv

import tacgraph_gym  # noqa: F401  (registers the envs)
from policies.cli import main
from policies.distributed.tasks import Backend
from policies.distributed.vec_env import RayVecEnv
from policies.imitation import ImitationConfig, collect_demonstrations
from policies.train import TrainConfig, env_kwargs

ENV_ID = "tacgraph_gym:TacGraph/PegInsertionDiscrete-v0"  # actors import the package
KWARGS = env_kwargs(TrainConfig(object="cylinder", particles=1, discrete=True))
#: Two pokes, then insert; on two envs.
ACTIONS = [np.array([0, 3]), np.array([5, 1]), np.array([7, 7])]


def _rollout(vec_env) -> list:
    """Observations, rewards, dones and infos' success flags along ACTIONS, from reset."""
    try:
        steps = [(vec_env.reset(), None, None, None)]
        for action in ACTIONS:
            observation, reward, done, infos = vec_env.step(action)
            steps.append((observation, reward, done, [info.get("is_success") for info in infos]))
        return steps
    finally:
        vec_env.close()


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[key], b[key]) for key in a)
    if isinstance(a, tuple | list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    return a == b


def test_ray_actors_roll_out_what_the_local_vector_env_does(ray_instance):
    # SubprocVecEnv is training's local vector env for several envs (DummyVecEnv would also
    # agree, but stores rewards as float32).
    local = make_vec_env(
        ENV_ID, n_envs=2, seed=11, vec_env_cls=SubprocVecEnv, env_kwargs=KWARGS,
        vec_env_kwargs={"start_method": "spawn"},
    )  # fmt: skip
    remote = make_vec_env(ENV_ID, n_envs=2, seed=11, vec_env_cls=RayVecEnv, env_kwargs=KWARGS)
    expected, found = _rollout(local), _rollout(remote)
    assert expected[-1][2].all()  # the insert action ended both episodes
    assert _same(found, expected)


def test_a_dead_actor_is_restarted_and_its_episode_cut_short(ray_instance):
    env = make_vec_env(ENV_ID, n_envs=2, seed=11, vec_env_cls=RayVecEnv, env_kwargs=KWARGS)
    try:
        before = env.reset()
        ray_instance.kill(env._actors[1], no_restart=True)
        observation, reward, done, infos = env.step(np.array([0, 0]))
        assert list(done) == [False, True] and reward[1] == 0.0
        assert infos[1]["env_restarted"] and infos[1]["TimeLimit.truncated"]
        assert np.array_equal(infos[1]["terminal_observation"]["pokes_used"], [0.0])
        assert observation["pokes_used"][1, 0] == 0.0  # a fresh episode
        assert before["pokes_used"][1, 0] == 0.0 and observation["pokes_used"][0, 0] == 1.0
        assert env.restarts == [0, 1]
        env.step(np.array([7, 7]))  # the restarted actor steps on
        ray_instance.kill(env._actors[0], no_restart=True)  # dead before a reset
        assert env.reset()["pokes_used"].tolist() == [[0.0], [0.0]]
        assert env.restarts == [1, 1]
    finally:
        env.close()


def test_more_envs_than_the_clusters_cpus_are_refused_at_once(ray_instance):
    with pytest.raises(RuntimeError, match="3 envs need 3 CPUs of the Ray cluster, which has 2"):
        make_vec_env(ENV_ID, n_envs=3, seed=0, vec_env_cls=RayVecEnv, env_kwargs=KWARGS)


def test_train_with_the_ray_backend_writes_a_run(ray_instance, tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["train", "--algo", "ppo", "--discrete", "--object", "cylinder", "--particles", "1"]
    argv += ["--n-envs", "2", "--timesteps", "8", "--eval-episodes", "1", "--backend", "ray"]
    assert main([*argv, "--out", str(out), "--quiet"]) == 0
    assert (out / "model.zip").is_file() and (out / "learning_curve.png").is_file()
    assert sorted(p.name for p in (out / "monitor").iterdir()) == [
        "0.monitor.csv",
        "1.monitor.csv",
    ]
    assert json.loads((out / "config.json").read_text())["n_envs"] == 2


def test_demonstrations_on_ray_are_the_local_ones(ray_instance):
    config = ImitationConfig(objects=("cylinder", "rectangle"), grasps=2, budgets=(1,), particles=1)
    local = collect_demonstrations(config, progress=False)
    remote = collect_demonstrations(config, progress=False, backend=Backend("ray", workers=2))
    assert np.array_equal(local.actions, remote.actions)
    assert np.array_equal(local.outcomes, remote.outcomes, equal_nan=True)
    assert np.array_equal(local.grasps, remote.grasps) and list(local.grasps) == [0, 1]
    assert all(
        np.array_equal(local.observations[k], remote.observations[k]) for k in local.observations
    )
