"""TacGraph's particle schedule, as pure rules on the particles' costs and poses.

Which steps are redone (:func:`check_step`), which redos run (:func:`schedule_redos`), which
particles are retired (:func:`hopeless`, :func:`duplicates`) and how many the contact steps keep
(:func:`rank_for_cull`, :func:`cull_count`). A cost is a particle's H, its factor-graph cost
(half a χ², dimensionless); the estimator (:mod:`estimation.tacgraph.estimator`) applies the
rules.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Sequence

import numpy as np

from estimation.tacgraph.particles import pose_distances_m


class StepCheck(enum.Enum):
    """What step control makes of one particle's Gauss-Newton step at a contact."""

    #: Kept as it is.
    CONVERGED = "converged"
    #: H above staying put: redone from the previous estimate.
    OVERSHOOT = "overshoot"
    #: H rose by more than the limit: redone from the result, which may have stopped short.
    RISE = "rise"


def check_step(cost: float, previous_cost: float, stay_cost: float, rise_limit: float) -> StepCheck:
    """Whether a Gauss-Newton step needs redoing.

    Args:
        cost: H after the step.
        previous_cost: H before it.
        stay_cost: H had it stayed put: ``previous_cost`` plus the new factors at the
            previous estimate and the new variables' guesses.
        rise_limit: The rise of H past which the step is redone from its result
            (``TacGraphConfig.redo_rise``).
    """
    if cost > stay_cost:
        return StepCheck.OVERSHOOT
    if cost > previous_cost + rise_limit:
        return StepCheck.RISE
    return StepCheck.CONVERGED


class RedoAction(enum.Enum):
    """What the schedule does with one requested redo."""

    #: Redone by Levenberg-Marquardt: within the step's limit.
    REDO = "redo"
    #: Redone by Levenberg-Marquardt past the limit: the particle could still become the
    #: estimate.
    CONTEND = "contend"
    #: Held at its start where that has the lower H (no LM to spare).
    HOLD = "hold"
    #: Left as Gauss-Newton put it: too far behind the best to matter.
    SKIP = "skip"


def schedule_redos(
    previous_costs: Sequence[float],
    best_cost: float,
    limit: int,
    contenders: int,
    margin: float,
    apply: Callable[[int, RedoAction], float],
) -> list[RedoAction]:
    """Decides, and has ``apply`` carry out, the redos that step control asked for.

    In order of H before the step: the first ``limit`` are redone; past them, up to
    ``contenders`` more whose H before the step is below the best H after it so far, as only
    those can still become the estimate; the rest are held. All stops at the first one
    whose H before the step is more than ``margin`` above the best H after it so far: the
    step's factors only add to H, so it ends at least that far behind however well LM does
    (and every later one is further behind).

    Args:
        previous_costs: H before the step, per requested redo.
        best_cost: The lowest H after the step among the particles that asked for no redo.
        limit: How many redos run whatever the H.
        contenders: How many more may run past ``limit``.
        margin: The H margin past which redos stop.
        apply: Carries out action (REDO, CONTEND or HOLD) on the request of that index,
            and returns the particle's H after it.

    Returns:
        Per request, in their order, what was done (SKIP for those not reached).
    """
    actions = [RedoAction.SKIP] * len(previous_costs)
    order = sorted(range(len(previous_costs)), key=lambda index: previous_costs[index])
    best = best_cost
    for rank, index in enumerate(order):
        previous_cost = previous_costs[index]
        if previous_cost > best + margin:
            break
        if rank < limit:
            action = RedoAction.REDO
        elif contenders and previous_cost < best:
            action = RedoAction.CONTEND
            contenders -= 1
        else:
            action = RedoAction.HOLD
        actions[index] = action
        best = min(best, apply(index, action))
    return actions


def best_settled_cost(costs: Sequence[float], settled: Sequence[bool]) -> float:
    """The lowest of ``costs`` where ``settled`` (alive, and asked for no redo); +inf if none."""
    return min((cost for cost, done in zip(costs, settled, strict=True) if done), default=np.inf)


def hopeless(costs: Sequence[float], alive: Sequence[bool], margin: float) -> list[bool]:
    """Which live particles to retire for an H more than ``margin`` above the best live one's.

    Their weight is below exp(-margin), zero in float64 at the default margin, and each costs
    as much to update as the others.
    """
    live = [cost for cost, on in zip(costs, alive, strict=True) if on]
    if not live:
        return [False] * len(costs)
    best = min(live)
    return [on and cost > best + margin for cost, on in zip(costs, alive, strict=True)]


def duplicates(rest_T: np.ndarray, costs: Sequence[float], limit_m: float) -> np.ndarray:
    """Which particles to retire for having converged onto one with a lower H.

    A particle closer than ``limit_m`` (:func:`~estimation.tacgraph.particles.pose_distances_m`)
    to one with a lower H that is itself kept follows the same basin and adds nothing but
    cost: the lower-H one stands for both.

    Args:
        rest_T: (A, 4, 4) the live particles' rest poses.
        costs: (A,) their H.
        limit_m: The distance below which two particles are one.

    Returns:
        (A,) bool, in the order of ``rest_T``.
    """
    retired = np.zeros(len(costs), dtype=bool)
    if len(costs) < 2:
        return retired
    order = sorted(range(len(costs)), key=lambda index: costs[index])
    ranked = rest_T[order]
    close = pose_distances_m(ranked, ranked) < limit_m
    kept: list[int] = []
    for rank, index in enumerate(order):
        if close[rank, kept].any():
            retired[index] = True
        else:
            kept.append(rank)
    return retired


def cull_pending(drawn: int, count: int, oversample: int) -> bool:
    """Whether a contact step will cut the ``drawn`` initial particles down to ``count``.

    It will unless t = 0 drew the paper's K exactly (``oversample`` 1, and no tied candidates
    past K).
    """
    return not (oversample == 1 and drawn <= count)


def rank_for_cull(costs: Sequence[float], alive: Sequence[bool]) -> list[int]:
    """The particles' indices by H, lowest first, the retired ones last (stable)."""
    return sorted(range(len(costs)), key=lambda index: costs[index] if alive[index] else np.inf)


def cull_count(ranked_costs: Sequence[float], count: int, tie_margin: float, most: int) -> int:
    """How many of the particles a cull keeps, ranked by :func:`rank_for_cull`.

    The ``count`` lowest H, and past them those whose H is within ``tie_margin`` of the
    ``count``-th, up to ``most`` in all (``most`` = ``count``: no ties kept). One poke often
    tells the particles apart by noise only, and the ties keep the candidates that the next
    contact can still tell apart. An infinite H at the ``count``-th keeps no ties.

    Args:
        ranked_costs: The particles' H (a retired particle's as it was), in rank order.
        count: K.
        tie_margin: The H margin of a tie.
        most: The most particles kept.
    """
    if len(ranked_costs) <= count:
        return count
    limit = ranked_costs[count - 1] + tie_margin
    limit = limit if np.isfinite(limit) else -np.inf
    keep = count
    while keep < min(most, len(ranked_costs)) and ranked_costs[keep] <= limit:
        keep += 1
    return keep
