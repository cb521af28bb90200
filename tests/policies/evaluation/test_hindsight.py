"""The hindsight ceiling's search, on made-up outcomes, and the gap it sets."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from policies.evaluation.active_touch import gap_closed, gap_interval
from policies.evaluation.hindsight import hindsight_best, outcome_key
from policies.evaluation.results import EpisodeResult
from tacgraph_gym.sim.pokes import Poke

POKES = tuple(Poke(tilt_rad=0.1 * i, azimuth_rad=0.0, target_xy_m=(0.0, 0.0)) for i in range(4))
BASE = EpisodeResult(
    object="o", estimator="e", regime="tactile", tactile="oracle", policy="hindsight", seed=0,
    budget=0, clearance_mm=3.0, steps=(), final_add_mm=0.0, inserted=False, pokes=(),
    insertion_max_force_n=0.0, insertion_depth_m=0.0, wall_s=0.0,
)  # fmt: skip


def outcome_table(table: dict[tuple[int, ...], tuple[bool, float]]):
    """A ``play`` that looks each poke sequence (by index) up, and counts its calls."""
    calls = []

    def play(pokes):
        key = tuple(POKES.index(poke) for poke in pokes)
        calls.append(key)
        inserted, add = table.get(key, (False, 9.0))
        return dataclasses.replace(BASE, pokes=tuple(pokes), inserted=inserted, final_add_mm=add)

    return play, calls


def better(a: EpisodeResult, b: EpisodeResult) -> bool:
    return outcome_key(a) > outcome_key(b)


def test_outcomes_rank_an_insertion_first_then_a_lower_add():
    good = dataclasses.replace(BASE, inserted=True, final_add_mm=5.0)
    close = dataclasses.replace(BASE, inserted=False, final_add_mm=0.1)
    assert better(good, close) and not better(close, good)
    assert better(dataclasses.replace(good, final_add_mm=1.0), good)


def test_budget_one_is_exhaustive_and_greedy_beyond():
    play, calls = outcome_table(
        {(2,): (True, 1.0), (1,): (True, 0.5), (1, 3): (True, 0.2), (2, 3): (True, 0.01)}
    )
    best = hindsight_best(play, budgets=(1, 2), candidates=POKES)
    assert best[1].pokes == (POKES[1],)  # the best single poke of all four
    # Greedy: (2, 3) would be better still, but only the best single poke is extended.
    assert best[2].pokes == (POKES[1], POKES[3])
    assert calls == [(), (0,), (1,), (2,), (3,), (1, 0), (1, 2), (1, 3)]


def test_a_larger_budget_never_does_worse_and_may_stop_early():
    play, _ = outcome_table({(0,): (True, 0.3), (0, 1): (False, 0.1), (0, 2): (False, 2.0)})
    best = hindsight_best(play, budgets=(1, 2, 3), candidates=POKES)
    assert best[2].pokes == (POKES[0],) and best[2].inserted  # stopping after one is best
    assert best[3].inserted
    play, _ = outcome_table({(): (True, 0.2)})
    assert (
        hindsight_best(play, budgets=(1,), candidates=POKES)[1].pokes == ()
    )  # inserting at once is allowed


def test_budgets_beyond_the_candidates_keep_the_best_found():
    play, calls = outcome_table({(0, 1, 2, 3): (True, 0.1)})
    best = hindsight_best(play, budgets=(6,), candidates=POKES)
    assert len(best[6].pokes) <= len(POKES) and len(calls) == 1 + 4 + 3 + 2 + 1


@pytest.mark.parametrize(
    ("policy", "floor", "ceiling", "share"),
    [(15, 10, 20, 0.5), (10, 10, 20, 0.0), (20, 10, 20, 1.0), (8, 10, 20, -0.2), (5, 9, 9, None)],
)
def test_gap_closed(policy, floor, ceiling, share):
    assert gap_closed(policy, floor, ceiling) == (None if share is None else pytest.approx(share))


def test_the_gap_interval_is_paired_over_the_grasps():
    rng = np.random.default_rng(3)
    floor = rng.random(80) < 0.8
    ceiling = floor | (rng.random(80) < 0.8)  # the ceiling inserts wherever the floor does
    assert gap_interval(ceiling, floor, ceiling, np.random.default_rng(0)) == (1.0, 1.0)
    assert gap_interval(floor, floor, ceiling, np.random.default_rng(0)) == (0.0, 0.0)
    # A policy that takes half of the gap's grasps: its interval holds one half, and with
    # 80 grasps it is wide.
    gained = np.flatnonzero(ceiling & ~floor)
    half = floor.copy()
    half[gained[::2]] = True
    low, high = gap_interval(half, floor, ceiling, np.random.default_rng(0))
    share = gap_closed(half.sum(), floor.sum(), ceiling.sum())
    assert low < share < high and high - low > 0.3
    # No rise above the floor, or no grasps: no interval.
    assert gap_interval(floor, floor, floor, np.random.default_rng(0)) is None
    assert gap_interval(np.zeros(0), np.zeros(0), np.zeros(0), np.random.default_rng(0)) is None
    with pytest.raises(ValueError):
        gap_interval(floor, floor[:-1], ceiling, np.random.default_rng(0))
