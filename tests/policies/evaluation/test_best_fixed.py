"""The best-fixed reference: every order of the paper's pokes, the best kept per object."""

from __future__ import annotations

import dataclasses

import pytest

from policies.evaluation.best_fixed import (
    fixed_sequences,
    play_fixed_sequences,
    select_best_fixed,
)
from policies.evaluation.config import EvaluationConfig
from policies.evaluation.results import EpisodeResult
from policies.evaluation.runner import run_evaluation
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES

A, B, C = PAPER_POKES
BASE = EpisodeResult(
    object="o", estimator="e", regime="tactile", tactile="oracle", policy="best-fixed", seed=0,
    budget=1, clearance_mm=3.0, steps=(), final_add_mm=1.0, inserted=False, pokes=(),
    insertion_max_force_n=0.0, insertion_depth_m=0.0, wall_s=0.0,
)  # fmt: skip


def run(pokes, seed, inserted, add=1.0, **fields):
    return dataclasses.replace(
        BASE, pokes=tuple(pokes), seed=seed, inserted=inserted, final_add_mm=add,
        budget=len(pokes), **fields,
    )  # fmt: skip


def test_sequences_are_every_order_paper_first_and_stop_at_three():
    assert fixed_sequences(0) == [()]
    assert fixed_sequences(1) == [(A,), (B,), (C,)]
    assert len(fixed_sequences(2)) == 6 and fixed_sequences(2)[0] == (A, B)
    assert fixed_sequences(3)[0] == (A, B, C) and len(fixed_sequences(5)) == 6
    with pytest.raises(ValueError, match="budget"):
        fixed_sequences(-1)


def test_every_sequence_is_played_at_every_budget():
    played = play_fixed_sequences(lambda pokes, budget: run(pokes, 0, False), budgets=(1, 2))
    assert [episode.pokes for episode in played] == fixed_sequences(1) + fixed_sequences(2)


def test_the_sequence_with_most_insertions_wins_for_all_grasps_of_an_object():
    # B inserts on both grasps, A on one; per grasp, hindsight would mix them, this may not.
    episodes = [run((A,), 0, True, 0.1), run((A,), 1, False), run((B,), 0, True, 0.5),
                run((B,), 1, True, 0.5), run((C,), 0, False), run((C,), 1, True)]  # fmt: skip
    kept = select_best_fixed(episodes)
    assert [(e.pokes, e.seed) for e in kept] == [((B,), 0), ((B,), 1)]


def test_ties_go_to_the_lower_add_then_the_paper_order_and_groups_stay_apart():
    episodes = [run((A,), 0, True, 0.9), run((B,), 0, True, 0.2), run((C,), 0, True, 0.2)]
    other = [run((A,), 0, True, 0.2, clearance_mm=2.0), run((B,), 0, True, 0.9, clearance_mm=2.0)]
    kept = select_best_fixed(episodes + other)
    assert [(e.pokes, e.clearance_mm) for e in kept] == [((B,), 3.0), ((A,), 2.0)]


def test_evaluation_keeps_one_episode_per_grasp_and_budget():
    config = EvaluationConfig(
        objects=("wrench",), policies=("scripted", "best-fixed"), budgets=(1, 2), episodes=1,
        seed=5, workers=1,
    )  # fmt: skip
    result = run_evaluation(config, progress=False)
    fixed = [e for e in result.episodes if e.policy == "best-fixed"]
    assert [e.budget for e in fixed] == [1, 2]
    assert [len(e.pokes) for e in fixed] == [1, 2]
    assert all(set(e.pokes) <= set(PAPER_POKES) for e in fixed)
