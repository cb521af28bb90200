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

from policies.evaluation.results import EpisodeResult
from tacgraph_gym.sim.poke_catalogue import CANONICAL_POKES
from tacgraph_gym.sim.pokes import Poke

__all__ = ["CANDIDATES", "better", "hindsight_best"]

#: What the hindsight policy chooses from: the discrete env's pokes.
CANDIDATES: tuple[Poke, ...] = tuple(named.poke for named in CANONICAL_POKES)


def better(a: EpisodeResult, b: EpisodeResult) -> bool:
    """Whether episode ``a`` turned out better than ``b``: inserted, then a lower final ADD."""
    return (a.inserted, -a.final_add_mm) > (b.inserted, -b.final_add_mm)


def hindsight_best(
    play: Callable[[Sequence[Poke]], EpisodeResult],
    budgets: Sequence[int],
    candidates: Sequence[Poke] = CANDIDATES,
) -> dict[int, EpisodeResult]:
    """The hindsight-best episode of one grasp at every budget.

    Args:
        play: Runs the grasp's episode with the given pokes, then inserts; the same pokes
            must give the same episode.
        budgets: The poke budgets to report (non-negative).
        candidates: The pokes to choose from, each made at most once an episode.

    Returns:
        budget -> the best episode of at most that many pokes. Plays
        ``1 + C + (C − 1) + ...`` episodes for C candidates, up to the largest budget.
    """
    best_overall = play(())
    results = {0: best_overall}
    prefix: tuple[Poke, ...] = ()
    for budget in range(1, max(budgets, default=0) + 1):
        remaining = [poke for poke in candidates if poke not in prefix]
        if not remaining:
            results[budget] = best_overall
            continue
        best_here: EpisodeResult | None = None
        for poke in remaining:
            trial = play((*prefix, poke))
            if best_here is None or better(trial, best_here):
                best_here = trial
        assert best_here is not None
        prefix = best_here.pokes
        if better(best_here, best_overall):
            best_overall = best_here
        results[budget] = best_overall
    return {budget: results[budget] for budget in budgets}
