"""The best fixed sequence of the paper's pokes: the reference a tuned script would reach.

For every budget b it plays each ordered sequence of b distinct pokes of the paper's protocol
(:data:`~tacgraph_gym.sim.poke_catalogue.PAPER_POKES`: 3 sequences at budget 1, 6 at 2 and
at 3) on every grasp, then keeps, per object, clearance and budget, the one sequence that
inserts most often over the run's grasps (the lower mean final ADD on a tie, then the first
in the paper's order). The choice is made on the very grasps it is scored on, so it is a
slightly optimistic reference: what the best script for that object would do.
"""

from __future__ import annotations

import itertools
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence

import numpy as np

from policies.evaluation.results import EpisodeResult
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.sim.pokes import Poke

__all__ = ["fixed_sequences", "play_fixed_sequences", "select_best_fixed"]


def fixed_sequences(budget: int, pokes: Sequence[Poke] = PAPER_POKES) -> list[tuple[Poke, ...]]:
    """Every ordered sequence of ``min(budget, len(pokes))`` distinct pokes, paper order first.

    Raises:
        ValueError: For a negative budget.
    """
    if budget < 0:
        raise ValueError(f"budget must be >= 0, got {budget}")
    return list(itertools.permutations(pokes, min(budget, len(pokes))))


def play_fixed_sequences(
    play: Callable[[Sequence[Poke], int], EpisodeResult],
    budgets: Iterable[int],
    pokes: Sequence[Poke] = PAPER_POKES,
) -> list[EpisodeResult]:
    """One grasp's episodes: every fixed sequence at every budget.

    Args:
        play: Runs the grasp's episode with the given pokes at the given budget, then
            inserts.
        budgets: The budgets to play.
        pokes: The pokes the sequences are made of.
    """
    return [
        play(sequence, budget) for budget in budgets for sequence in fixed_sequences(budget, pokes)
    ]


def select_best_fixed(episodes: Iterable[EpisodeResult]) -> list[EpisodeResult]:
    """Keeps the best sequence's episodes per (object, regime, clearance, budget, estimator).

    Args:
        episodes: :func:`play_fixed_sequences`'s episodes of every grasp of the run.

    Returns:
        The chosen sequence's episodes, one per grasp, in the order given.
    """
    episodes = list(episodes)
    groups: dict[tuple, dict[tuple[Poke, ...], list[EpisodeResult]]] = defaultdict(dict)
    for episode in episodes:
        key = (episode.object, episode.regime, episode.clearance_mm, episode.budget,
               episode.estimator)  # fmt: skip
        groups[key].setdefault(tuple(episode.pokes), []).append(episode)
    chosen: set[int] = set()
    for sequences in groups.values():
        best = max(
            sequences.values(),
            key=lambda runs: (
                sum(bool(run.inserted) for run in runs),
                -float(np.mean([run.final_add_mm for run in runs])),
            ),
        )  # max keeps the first of equals: the paper's order
        chosen.update(id(run) for run in best)
    return [episode for episode in episodes if id(episode) in chosen]
