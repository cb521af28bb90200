"""The ceiling of active touch: a policy that chooses each poke knowing how it turns out.

For one grasp it replays the episode (the same seeds, so the same grasp, sensor noise and
estimator draws) with each candidate poke and keeps the one whose insertion turns out best:
a success first, then the lower final ADD. At budget 1 the search is exhaustive over the
candidates; beyond it, greedy: the best sequence of b − 1 pokes is extended by each remaining
candidate in turn. At every budget the result is the best sequence tried of at most that many
pokes, inserting without poking included, since in hindsight it knows when to stop. It uses
the truth, so no robot could run it; it bounds what a policy choosing among the same
candidates could reach, and greedy makes it a lower bound of the true ceiling beyond budget 1.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TypeVar

from policies.evaluation.results import EpisodeResult
from tacgraph_gym.sim.poke_catalogue import CANONICAL_POKES
from tacgraph_gym.sim.pokes import Poke

__all__ = ["CANDIDATES", "greedy_search", "hindsight_best", "outcome_key"]

C = TypeVar("C")
T = TypeVar("T")

#: What the hindsight policy chooses from: the discrete env's pokes.
CANDIDATES: tuple[Poke, ...] = tuple(named.poke for named in CANONICAL_POKES)


def outcome_key(episode: EpisodeResult) -> tuple[bool, float]:
    """Orders episodes by outcome, the best largest: inserted, then a lower final ADD."""
    return bool(episode.inserted), -episode.final_add_mm


def greedy_search(
    play: Callable[[tuple[C, ...]], T],
    budgets: Sequence[int],
    candidates: Sequence[C],
    key: Callable[[T], tuple],
) -> dict[int, tuple[tuple[C, ...], T]]:
    """The best sequence of at most b candidates for every budget b, as described above.

    Args:
        play: The outcome of a sequence (the same sequence must give the same outcome).
        budgets: The budgets to report (non-negative).
        candidates: What each step chooses from, each at most once a sequence.
        key: Orders outcomes: the largest is the best.

    Returns:
        budget -> (the best sequence, its outcome). Plays ``1 + C + (C − 1) + ...``
        sequences for C candidates, up to the largest budget.
    """
    best: tuple[tuple[C, ...], T] = ((), play(()))
    results = {0: best}
    prefix: tuple[C, ...] = ()
    for budget in range(1, max(budgets, default=0) + 1):
        remaining = [item for item in candidates if item not in prefix]
        if remaining:
            trials = [((*prefix, item), play((*prefix, item))) for item in remaining]
            best_here = trials[0]
            for trial in trials[1:]:
                if key(trial[1]) > key(best_here[1]):  # the first, on a tie
                    best_here = trial
            prefix = best_here[0]
            if key(best_here[1]) > key(best[1]):
                best = best_here
        results[budget] = best
    return {budget: results[budget] for budget in budgets}


def hindsight_best(
    play: Callable[[Sequence[Poke]], EpisodeResult],
    budgets: Sequence[int],
    candidates: Sequence[Poke] = CANDIDATES,
) -> dict[int, EpisodeResult]:
    """The hindsight-best episode of one grasp at every budget (:func:`greedy_search`).

    Args:
        play: Runs the grasp's episode with the given pokes, then inserts; the same pokes
            must give the same episode.
        budgets: The poke budgets to report (non-negative).
        candidates: The pokes to choose from, each made at most once an episode.

    Returns:
        budget -> the best episode of at most that many pokes.
    """
    found = greedy_search(play, budgets, candidates, outcome_key)
    return {budget: episode for budget, (_, episode) in found.items()}
