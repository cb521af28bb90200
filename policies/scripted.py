"""What a policy is, the fixed and random ones, and every policy by name.

A policy is built fresh for each episode, reset with the known meshes and a generator of
its own, shown each tactile observation, and asked for each poke in turn until it returns
None (insert now). The active one is :mod:`policies.info_gain`; a trained SB3 model acts
through :mod:`policies.learned`.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from estimation.interface import Estimate, Observation, Scene
from estimation.lazy import import_object
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.sim.pokes import Poke

__all__ = ["POLICIES", "Policy", "RandomPolicy", "ScriptedPolicy", "make_policy"]


class Policy(Protocol):
    """What the evaluation asks of a policy (see the module docstring)."""

    name: str

    def reset(self, scene: Scene, rng: np.random.Generator, budget: int = 3) -> None:
        """Starts an episode.

        Args:
            scene: The known meshes.
            rng: The only randomness the policy may draw from.
            budget: The most pokes it may make (the evaluation stops it there in any case).
        """

    def observe(self, observation: Observation) -> None:
        """The latest tactile observation (only learned policies read it)."""

    def next_poke(self, estimate: Estimate, pokes_done: int) -> Poke | None:
        """The next poke given the latest estimate, or None to insert now."""


class ScriptedPolicy:
    """The paper's protocol: its three fixed angled pokes (``PAPER_POKES``), then insert."""

    name = "scripted"

    def reset(self, scene: Scene, rng: np.random.Generator, budget: int = 3) -> None:
        """Nothing to prepare: the pokes are fixed."""

    def observe(self, observation: Observation) -> None:
        """Unused: the pokes are fixed."""

    def next_poke(self, estimate: Estimate, pokes_done: int) -> Poke | None:
        """The next poke, or None to insert now.

        Args:
            estimate: The estimator's latest output (unused: the pokes are fixed).
            pokes_done: How many pokes this episode has made so far.
        """
        return PAPER_POKES[pokes_done] if pokes_done < len(PAPER_POKES) else None


class RandomPolicy:
    """A baseline: as many pokes as the budget allows, each uniformly random, then insert.

    Each poke is ``Poke.from_action`` of an action drawn uniformly from [-1, 1]^4, over the
    built-in environment's poke region.
    """

    name = "random"

    def __init__(self) -> None:
        self._rng: np.random.Generator | None = None
        self._budget = len(PAPER_POKES)

    def reset(self, scene: Scene, rng: np.random.Generator, budget: int = 3) -> None:
        """Keeps ``rng``: every poke is drawn from it, so a seeded generator repeats them."""
        self._rng = rng
        self._budget = budget

    def observe(self, observation: Observation) -> None:
        """Unused: the pokes are random."""

    def next_poke(self, estimate: Estimate, pokes_done: int) -> Poke | None:
        """A fresh random poke, or None once the budget's pokes have been made.

        Args:
            estimate: The estimator's latest output (unused).
            pokes_done: How many pokes this episode has made so far.

        Raises:
            RuntimeError: Before :meth:`reset`.
        """
        if self._rng is None:
            raise RuntimeError("RandomPolicy: next_poke() before reset(); call reset() first")
        if pokes_done >= self._budget:
            return None
        return Poke.random(self._rng)


#: Policies by name, as ``"module:Class"``: each is imported when first made, and built
#: fresh per episode.
POLICIES: dict[str, str] = {
    "scripted": "policies.scripted:ScriptedPolicy",
    "random": "policies.scripted:RandomPolicy",
    "info-gain": "policies.info_gain:InfoGainPolicy",
    "expected-success": "policies.expected_success:ExpectedSuccessPolicy",
}


def make_policy(name: str) -> Policy:
    """A fresh policy by name.

    Args:
        name: One of :data:`POLICIES`, or ``ALGO:PATH`` for a trained SB3 model (e.g.
            ``ppo:policies/checkpoints/ppo_wrench.zip``, see :mod:`policies.learned`).

    Raises:
        ValueError: For an unknown name or algorithm, or a model that does not fit the env.
        FileNotFoundError: For a model file that does not exist.
    """
    if name in POLICIES:
        return import_object(POLICIES[name])()
    if ":" in name:
        from policies.learned import LearnedPolicy

        algo, path = name.split(":", 1)
        return LearnedPolicy(algo, path)
    raise ValueError(
        f"unknown policy {name!r}; choose from {', '.join(POLICIES)}, or ALGO:PATH for a "
        "trained model (e.g. ppo:runs/ppo/model.zip)"
    )
