"""Imitation of the hindsight search: the data, the fit, the CLI, the fine-tune."""

from __future__ import annotations

import dataclasses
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
    fit_targets,
    reference_success,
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
    # Outcomes as if only the teacher's action inserted from each state.
    outcomes = np.zeros((len(rows), COMMIT_ACTION + 1), np.float32)
    outcomes[np.arange(len(rows)), actions] = 1.0
    yield env, Demonstrations(observations, actions, np.repeat(np.arange(4), 3)[: len(rows)],
                              np.full(len(rows), 3), np.ones(4, bool), outcomes)  # fmt: skip
    env.close()


def _assert_acts_as_the_teacher(model, demonstrations):
    """SB3's deterministic action on each demonstrated state is the teacher's."""
    for index, action in enumerate(demonstrations.actions):
        observation = {key: value[index] for key, value in demonstrations.observations.items()}
        assert int(model.predict(observation, deterministic=True)[0]) == action


def test_cloning_a_fixed_teacher_reproduces_its_choices(scripted_states):
    env, demonstrations = scripted_states
    config = ImitationConfig(epochs=150, hidden=(32, 32), target="teacher")
    model, curve = behaviour_cloning(demonstrations, config, env)
    assert curve["train_accuracy"][-1] == 1.0 and curve["train_loss"][-1] < curve["train_loss"][0]
    _assert_acts_as_the_teacher(model, demonstrations)


def test_fitting_the_outcomes_chooses_the_action_that_inserted(scripted_states):
    env, demonstrations = scripted_states
    config = ImitationConfig(epochs=200, hidden=(32, 32), target="outcomes")
    model, curve = behaviour_cloning(demonstrations, config, env)
    assert curve["train_success"][-1] == 1.0 and curve["train_loss"][-1] < curve["train_loss"][0]
    _assert_acts_as_the_teacher(model, demonstrations)
    # One action of eight inserts from each state: a random one 1/8 of the time.
    assert reference_success(demonstrations) == {"random": 0.125, "hindsight": 1.0}
    # The logits are log-odds of success, fitted level and all: near 1 for the action that
    # inserted and near 0 for the others (fitting a normalised log-softmax leaves them 0.1-0.5);
    # inserting after a poke is fitted to 0 (its demonstrated outcome is biased).
    from policies.learned import DiscreteActor

    actor = DiscreteActor.of(model.policy)
    assert actor is not None
    fitted = np.isfinite(demonstrations.outcomes)
    for index, action in enumerate(demonstrations.actions):
        logits = actor.logits({k: v[index] for k, v in demonstrations.observations.items()})
        probability = 1.0 / (1.0 + np.exp(-logits))
        others = np.delete(probability[fitted[index]], np.flatnonzero(fitted[index]) == action)
        assert probability[action] > 0.9 and others.max() < 0.1


def test_demonstrations_round_trip_without_pickles(scripted_states, tmp_path):
    _, demonstrations = scripted_states
    demonstrations.save(tmp_path / "demo.npz")
    loaded = Demonstrations.load(tmp_path / "demo.npz")
    np.testing.assert_array_equal(loaded.actions, demonstrations.actions)
    np.testing.assert_array_equal(loaded.outcomes, demonstrations.outcomes)
    assert set(loaded.observations) == set(demonstrations.observations)


def test_demonstrations_without_outcomes_load_but_refuse_the_outcome_target(
    scripted_states, tmp_path
):
    env, demonstrations = scripted_states
    arrays = {f"obs.{key}": value for key, value in demonstrations.observations.items()}
    arrays |= {"actions": demonstrations.actions, "grasps": demonstrations.grasps,
               "budgets": demonstrations.budgets, "inserted": demonstrations.inserted}  # fmt: skip
    np.savez_compressed(tmp_path / "old.npz", **arrays)  # as saved before outcomes were kept
    loaded = Demonstrations.load(tmp_path / "old.npz")
    assert loaded.outcomes.shape == (len(loaded.actions), COMMIT_ACTION + 1)
    assert np.isnan(loaded.outcomes).all()
    with pytest.raises(ValueError, match="no outcomes"):
        behaviour_cloning(loaded, ImitationConfig(epochs=1, target="outcomes"), env)
    behaviour_cloning(loaded, ImitationConfig(epochs=1, target="teacher"), env)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [("target", "argmax", "target must be one of"), ("clearances", (3.0, 0.0), "positive"),
     ("clearances", (), "at least one")],
)  # fmt: skip
def test_imitation_config_rejects_bad_fields(field, value, message):
    with pytest.raises(ValueError, match=message):
        ImitationConfig(**{field: value})


def test_grasps_cycle_through_objects_then_clearances():
    config = ImitationConfig(objects=("cylinder", "wrench"), clearances=(3.0, 2.0))
    assert [config.grasp(i) for i in range(5)] == [
        ("cylinder", 3.0), ("wrench", 3.0), ("cylinder", 2.0), ("wrench", 2.0), ("cylinder", 3.0)
    ]  # fmt: skip


def test_the_hindsight_search_labels_each_budgets_decisions():
    config = ImitationConfig(objects=("cylinder",), grasps=1, budgets=(1,), particles=1)
    demonstrations = collect_demonstrations(config, progress=False)
    # Budget 1: one decision at t = 0 with one poke left, a canonical poke or insert.
    assert len(demonstrations.actions) == 1 and 0 <= demonstrations.actions[0] <= COMMIT_ACTION
    assert demonstrations.observations["pokes_left"][0, 0] == 1.0
    assert demonstrations.observations["pokes_used"][0, 0] == 0.0
    # From t = 0 the search played all seven pokes and the insertion: eight outcomes, and
    # the teacher's action is one that turned out best.
    outcomes = demonstrations.outcomes[0]
    assert np.isin(outcomes, (0.0, 1.0)).all()
    assert outcomes[demonstrations.actions[0]] == outcomes.max()


def test_later_states_leave_out_the_pokes_already_made():
    config = ImitationConfig(objects=("wrench",), grasps=1, budgets=(2,), particles=1)
    demonstrations = collect_demonstrations(config, progress=False)
    # Budget 2: the state at t = 0 and the state after the chain's first poke.
    assert demonstrations.observations["pokes_used"][:, 0].tolist() == [0.0, 1.0]
    first, second = demonstrations.outcomes
    assert np.isfinite(first).all()
    made = np.flatnonzero(np.isnan(second))
    assert len(made) == 1 and first[made[0]] == first[:COMMIT_ACTION].max()


@pytest.mark.slow
def test_train_bc_then_evaluate_and_fine_tune_it(tmp_path, capsys):
    out = tmp_path / "bc"
    argv = ["train", "--algo", "bc", "--object", "cylinder", "--grasps", "1"]
    assert main([*argv, "--particles", "1", "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "behaviour cloning on" in printed and "the chosen action inserts from" in printed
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


def test_the_learned_policy_never_repeats_a_poke(scripted_states, tmp_path):
    from stable_baselines3 import PPO

    from policies.learned import LearnedPolicy

    env, demonstrations = scripted_states
    model = PPO("MultiInputPolicy", env, seed=3, device="cpu", policy_kwargs={"net_arch": [16]})
    model.save(tmp_path / "model.zip")
    policy = LearnedPolicy("ppo", tmp_path / "model.zip")
    observation = {key: value[0] for key, value in demonstrations.observations.items()}
    chosen = []
    for _ in range(COMMIT_ACTION):
        action = policy._discrete_action(observation)
        if action == COMMIT_ACTION:
            break
        chosen.append(action)
        policy._made.append(action)
    # The same observation each time: without the mask it would poke the same way again.
    assert len(chosen) == len(set(chosen)) >= 1
    policy.reset(None, np.random.default_rng(0))  # type: ignore[arg-type]
    assert policy._discrete_action(observation) == chosen[0]


def test_folding_the_input_scaling_keeps_the_outputs(scripted_states):
    import torch
    from stable_baselines3 import PPO

    from policies.imitation import fold_input_scaling

    env, demonstrations = scripted_states
    model = PPO("MultiInputPolicy", env, seed=1, device="cpu", policy_kwargs={"net_arch": [8]})
    raw = {
        k: torch.as_tensor(v, dtype=torch.float32) for k, v in demonstrations.observations.items()
    }
    generator = torch.Generator().manual_seed(0)
    scaling = {
        key: (torch.randn(value[0].numel(), generator=generator),
              torch.rand(value[0].numel(), generator=generator) + 0.1)
        for key, value in raw.items()
    }  # fmt: skip
    scaled = {
        key: ((value.reshape(len(value), -1) - scaling[key][0]) / scaling[key][1]).reshape(
            value.shape
        )
        for key, value in raw.items()
    }
    with torch.no_grad():
        logits = model.policy.get_distribution(scaled).distribution.logits
        values = model.policy.predict_values(scaled)
        fold_input_scaling(model.policy, scaling)
        torch.testing.assert_close(model.policy.get_distribution(raw).distribution.logits, logits)
        torch.testing.assert_close(model.policy.predict_values(raw), values)


def test_a_rerun_reuses_the_grasps_done_and_refuses_other_data(tmp_path, monkeypatch):
    import policies.imitation as imitation

    config = ImitationConfig(objects=("cylinder",), grasps=1, budgets=(1,), particles=1, epochs=2)
    first = imitation.train_imitation(config, tmp_path, progress=False)
    assert (tmp_path / "grasps" / "grasp_000000.npz").is_file()
    searched = []
    real = imitation.demonstrate

    def demonstrate(config, grasp):
        searched.append(grasp)
        return real(config, grasp)

    monkeypatch.setattr(imitation, "demonstrate", demonstrate)
    # Other training fields: the grasp is read back, not searched again.
    again = dataclasses.replace(config, target="teacher", epochs=3, hidden=(8,))
    assert (
        imitation.train_imitation(again, tmp_path, progress=False)["examples"] == first["examples"]
    )
    assert (
        searched == [] and json.loads((tmp_path / "config.json").read_text())["target"] == "teacher"
    )
    # One more grasp: only that one is searched (as after a kill, the finished ones stay).
    more = imitation.train_imitation(
        dataclasses.replace(config, grasps=2), tmp_path, progress=False
    )
    assert searched == [1] and more["grasps"] == 2
    with pytest.raises(ValueError, match="another seed; give another --out"):
        imitation.train_imitation(dataclasses.replace(config, seed=7), tmp_path, progress=False)


def test_a_backend_resuming_a_cache_files_each_grasp_under_its_own_index(tmp_path):
    from policies.distributed.tasks import Backend

    config = ImitationConfig(objects=("cylinder", "wrench"), grasps=1, budgets=(1,), particles=1)
    collect_demonstrations(config, progress=False, cache=tmp_path)
    first = Demonstrations.load(tmp_path / "grasp_000000.npz")
    # The backend yields positions in the list of grasps still to do (here [1, 2]), not grasps.
    more = dataclasses.replace(config, grasps=3)
    both = collect_demonstrations(more, progress=False, backend=Backend("process", workers=1),
                                  cache=tmp_path)  # fmt: skip
    assert sorted(set(both.grasps.tolist())) == [0, 1, 2]
    for grasp in range(3):
        assert Demonstrations.load(tmp_path / f"grasp_{grasp:06d}.npz").grasps.tolist() == [grasp]
    np.testing.assert_array_equal(
        Demonstrations.load(tmp_path / "grasp_000000.npz").outcomes, first.outcomes
    )


def test_inserting_after_a_poke_is_fitted_to_fail(scripted_states):
    _, demonstrations = scripted_states
    outcomes = demonstrations.outcomes.copy()
    outcomes[:, COMMIT_ACTION] = 1.0  # as if inserting had succeeded from every state
    targets = fit_targets(dataclasses.replace(demonstrations, outcomes=outcomes))
    used = demonstrations.observations["pokes_used"][:, 0]
    assert (targets[used == 0, COMMIT_ACTION] == 1.0).all()
    assert (targets[used > 0, COMMIT_ACTION] == 0.0).all()
    np.testing.assert_array_equal(targets[:, :COMMIT_ACTION], outcomes[:, :COMMIT_ACTION])


def test_dagger_labels_the_states_its_policy_reaches(tmp_path, monkeypatch):
    import policies.imitation as imitation
    from policies.learned import LearnedPolicy

    # Budget 3, the env's max_pokes that LearnedPolicy's observation space is built for.
    base = ImitationConfig(objects=("wrench",), grasps=1, budgets=(3,), particles=1, epochs=5)
    imitation.train_imitation(base, tmp_path / "bc", progress=False)
    model = tmp_path / "bc" / "model.zip"
    dagger = dataclasses.replace(base, init=str(model), dagger_grasps=1)
    summary = imitation.train_imitation(dagger, tmp_path / "bc", progress=False)
    assert summary["dagger_states"] == 2  # the states after the policy's first two pokes
    assert summary["teacher_inserted"] <= summary["grasps"] == 1  # the search's grasps only
    data = Demonstrations.load(tmp_path / "bc" / "demonstrations.npz")
    row, second = np.flatnonzero(data.on_policy)
    assert data.observations["pokes_used"][second, 0] == 2.0
    assert data.actions[row] == -1 and data.observations["pokes_used"][row, 0] == 1.0
    # The poke made is the policy's own first choice, so its outcome is the one left out.
    start = np.flatnonzero(~data.on_policy & (data.observations["pokes_used"][:, 0] == 0))[0]
    logits = LearnedPolicy("ppo", model).actor.logits(  # type: ignore[union-attr]
        {k: v[start] for k, v in data.observations.items()}
    )
    logits[COMMIT_ACTION] = -np.inf
    assert np.flatnonzero(np.isnan(data.outcomes[row])).tolist() == [int(np.argmax(logits))]
    # Inserting from a learner's state is a real outcome: fitted as it is, not as 0.
    assert np.isfinite(data.outcomes[row, COMMIT_ACTION])
    assert fit_targets(data)[row, COMMIT_ACTION] == data.outcomes[row, COMMIT_ACTION]

    # In a folder of its own, DAgger reads the demonstrations beside its model.
    def search(config, grasp):
        raise AssertionError("searched again")

    monkeypatch.setattr(imitation, "demonstrate", search)
    again = imitation.train_imitation(dagger, tmp_path / "dagger", progress=False)
    assert (
        again["examples"] == summary["examples"] and not (tmp_path / "dagger" / "grasps").exists()
    )
    # Another model's states are not mixed into the same folder.
    other = tmp_path / "other.zip"
    other.write_bytes(model.read_bytes() + b"\0")
    with pytest.raises(ValueError, match="another model"):
        imitation.train_imitation(dataclasses.replace(dagger, init=str(other)), tmp_path / "bc",
                                  progress=False)  # fmt: skip


def test_dagger_needs_a_model_to_play():
    with pytest.raises(ValueError, match="needs init"):
        ImitationConfig(budgets=(1, 2), dagger_grasps=3)
    assert main(["train", "--algo", "dagger", "--grasps", "1"]) == 2
