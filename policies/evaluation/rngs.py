"""The generators of an episode, keyed by its names (see :mod:`policies.evaluation.runner`).

Plain numpy, so a replay (:mod:`policies.replay`) keys its generators as the loop did.
"""

from __future__ import annotations

import zlib

import numpy as np

__all__ = ["episode_rngs", "policy_rng"]


def episode_rngs(
    episode_seed: int, object_name: str, estimator: str, regime: str, tactile: str, policy: str
) -> tuple[np.random.Generator, np.random.Generator]:
    """The (tactile-source, estimator) generators of one episode (see the module docstring).

    Keys are ``zlib.crc32`` of the "|"-joined names, so they are stable across processes and
    Python versions (``hash()`` of a string is not).
    """
    return _keyed_rng(episode_seed, object_name, regime, tactile, policy), _keyed_rng(
        episode_seed, object_name, estimator, regime, tactile, policy
    )


def policy_rng(
    episode_seed: int, object_name: str, regime: str, tactile: str, policy: str
) -> np.random.Generator:
    """The policy's generator of one episode.

    It is keyed like the tactile source's, not by the estimator, so a random policy makes
    the same pokes for every estimator (under a tag of its own, so its draws are not the
    sensor's).
    """
    return _keyed_rng(episode_seed, "policy", object_name, regime, tactile, policy)


def _keyed_rng(episode_seed: int, *names: str) -> np.random.Generator:
    key = zlib.crc32("|".join(names).encode("utf-8"))
    return np.random.default_rng([episode_seed, key])
