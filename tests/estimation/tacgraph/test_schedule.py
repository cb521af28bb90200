"""The particle schedule's rules on hand-made costs and poses."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.geometry.se3 import make_pose, pose_from_rotvec
from estimation.tacgraph.schedule import (
    RedoAction,
    StepCheck,
    best_settled_cost,
    check_step,
    cull_count,
    cull_pending,
    duplicates,
    hopeless,
    rank_for_cull,
    schedule_redos,
)


@pytest.mark.parametrize(
    "cost, expected",
    [
        (8.1, StepCheck.OVERSHOOT),  # above staying put (8.0)
        (8.0, StepCheck.RISE),  # not above staying put, but 3 above H before (4.0) + 1
        (5.1, StepCheck.RISE),
        (5.0, StepCheck.CONVERGED),  # a rise of exactly the limit
        (3.0, StepCheck.CONVERGED),
    ],
)
def test_a_step_is_redone_when_it_overshoots_or_rises_past_the_limit(cost, expected):
    assert check_step(cost, previous_cost=4.0, stay_cost=8.0, rise_limit=1.0) is expected


def test_an_unreachable_rise_limit_leaves_only_overshoots():
    assert check_step(1e6, 4.0, 8.0, 1e9) is StepCheck.OVERSHOOT
    assert check_step(7.9, 4.0, 8.0, 1e9) is StepCheck.CONVERGED


def _run(previous_costs, best, limit, contenders, margin, converged):
    """schedule_redos with particles whose redo reaches ``converged`` and whose hold leaves
    them at H 7.0 (the lower of their H after the step and at the start)."""
    calls = []

    def apply(index, action):
        calls.append((index, action))
        if action is RedoAction.HOLD:
            return 7.0
        return converged[index]

    actions = schedule_redos(previous_costs, best, limit, contenders, margin, apply)
    return actions, calls


@pytest.mark.parametrize("contenders", [0, 1])
def test_past_the_redo_limit_only_a_particle_that_could_still_win_is_redone(contenders):
    """With one redo a step and one contender: the second-best particle before the step
    (H 1.2) is redone, since the best H after the first redo (1.5) is above it; the third
    (H 1.6, so at least 1.6 after the step) is held, as is every one once the contender is
    spent; with no contender redos, both are held."""
    previous = [1.2, 1.0, 1.6]
    actions, calls = _run(previous, np.inf, 1, contenders, 5.0, converged=[1.3, 1.5, 1.7])
    second = RedoAction.CONTEND if contenders else RedoAction.HOLD
    assert actions == [second, RedoAction.REDO, RedoAction.HOLD]
    assert calls == [(1, RedoAction.REDO), (0, second), (2, RedoAction.HOLD)]


def test_a_contender_behind_a_particle_that_needs_no_redo_is_not_redone():
    """A particle outside the redos (its step converged) at H 1.1 is the best after the
    step: a contender whose H before the step was 1.2 cannot pass it."""
    actions, _ = _run([1.0, 1.2], 1.1, 1, 1, 5.0, converged=[1.5, 1.0])
    assert actions == [RedoAction.REDO, RedoAction.HOLD]


def test_redos_stop_at_the_first_particle_too_far_behind_the_best_after_the_step():
    """The best after the first redo is 2.0, so the margin 5 lets through H before the step
    up to 7.0: 6.5 is redone (it lowers the best to 1.0), then 6.5 is more than 5 above it;
    every later one is skipped too, and never handed to ``apply``."""
    previous = [9.0, 6.5, 1.5, 6.5]
    actions, calls = _run(previous, np.inf, 10, 0, 5.0, converged=[0.5, 1.0, 2.0, 0.5])
    assert actions == [RedoAction.SKIP, RedoAction.REDO, RedoAction.REDO, RedoAction.SKIP]
    assert [index for index, _ in calls] == [2, 1]


def test_without_a_limit_every_redo_within_the_margin_runs_in_order_of_h():
    previous = [3.0, 1.0, 2.0, 2.0]
    actions, calls = _run(previous, 2.5, len(previous), 0, 5.0, converged=[3.0, 1.0, 2.0, 2.0])
    assert actions == [RedoAction.REDO] * 4
    assert [index for index, _ in calls] == [1, 2, 3, 0]  # ties in their given order


def test_the_best_settled_cost_leaves_out_the_dead_and_the_pending():
    costs = [0.5, 1.0, 2.0, np.inf]
    assert best_settled_cost(costs, [False, True, True, False]) == 1.0
    assert best_settled_cost(costs, [False] * 4) == np.inf


def test_particles_past_the_retirement_margin_are_hopeless():
    costs = [1.0, 101.0, 101.5, 0.5, 300.0]
    alive = [True, True, True, False, True]  # the dead 0.5 does not set the best
    assert hopeless(costs, alive, 100.0) == [False, False, True, False, True]
    assert hopeless(costs, [False] * 5, 100.0) == [False] * 5


def test_a_particle_near_a_kept_lower_cost_one_is_a_duplicate():
    """Costs rank c (0.1), a (1.0), b (2.0), d (3.0): a is 0.3 mm from c, so retired; b is
    0.3 mm from a but 0.6 mm from c, and a is retired, so b is kept; d is turned 0.01 rad
    (0.2 mm at 20 mm a radian) from b, plus 0.1 mm: retired."""
    c = np.eye(4)
    a = make_pose(np.eye(3), [3e-4, 0.0, 0.0])
    b = make_pose(np.eye(3), [6e-4, 0.0, 0.0])
    d = b @ pose_from_rotvec([0.0, 0.0, 0.01], [1e-4, 0.0, 0.0])
    retired = duplicates(np.stack([a, b, c, d]), [1.0, 2.0, 0.1, 3.0], 5e-4)
    np.testing.assert_array_equal(retired, [True, False, False, True])
    np.testing.assert_array_equal(duplicates(np.stack([a, b]), [1.0, 2.0], 0.0), [False, False])
    np.testing.assert_array_equal(duplicates(a[None], [1.0], 5e-4), [False])


def test_only_the_paper_s_k_needs_no_cull():
    assert not cull_pending(drawn=16, count=16, oversample=1)
    assert cull_pending(drawn=17, count=16, oversample=1)  # a tied candidate past K
    assert cull_pending(drawn=16, count=16, oversample=3)


def test_the_cull_ranks_by_h_with_the_retired_last():
    order = rank_for_cull([2.0, 1.0, 0.5, 1.0, np.inf], [True, True, False, True, False])
    assert order == [1, 3, 0, 2, 4]


def test_a_cull_keeps_k_and_the_ties_with_the_kth_up_to_the_most():
    ranked = [0.4, 0.6, 0.9, 1.0, 1.3, 1.45, 2.0]
    assert cull_count(ranked, 3, 0.5, most=3) == 3  # ties not kept
    assert cull_count(ranked, 3, 0.5, most=12) == 5  # 1.0 and 1.3 within 0.5 of 0.9
    assert cull_count(ranked, 3, 0.5, most=4) == 4
    assert cull_count(ranked, 3, 0.6, most=12) == 6
    assert cull_count([0.4, 0.6, np.inf, np.inf], 3, 0.5, most=12) == 3  # a dead K-th
    assert cull_count([0.4, 0.6], 3, 0.5, most=12) == 3  # fewer than K: nothing to drop
