"""The generators of an episode, keyed by its names (see :mod:`policies.evaluation.runner`).

Plain numpy, so a replay (:mod:`policies.replay`) keys its generators as the loop did.
"""

from __future__ import annotations

import zlib

import numpy as np

__all__ = ["SHARED_KEYS", "episode_rngs", "policy_rng"]

#: A recording's ``rng_keys``: its generators were keyed without the policy (see
#: :func:`episode_rngs`). Recordings without it were keyed with the policy's name.
SHARED_KEYS = "shared-across-policies"


def episode_rngs(
    episode_seed: int,
    object_name: str,
    estimator: str,
    regime: str,
    tactile: str,
    policy: str | None = None,
) -> tuple[np.random.Generator, np.random.Generator]:
    """The (tactile-source, estimator) generators of one episode.

    Keyed by the episode seed and the names, not by the policy: every policy of a grasp sees
    the same sensor noise and the estimator the same draws, so two policies that make the
    same pokes get the same episode, and a difference between policies is their choices'
    alone (common random numbers). The tactile source's generator is not keyed by the
    estimator either, so every estimator sees the same observations. Keys are
    ``zlib.crc32`` of the "|"-joined names, so they are stable across processes and Python
    versions (``hash()`` of a string is not).

    Args:
        episode_seed: The episode's grasp seed.
        object_name: The object's label.
        estimator: The estimator's name.
        regime: The regime's name.
        tactile: The tactile source's name.
        policy: Key by this policy's name too, as episodes recorded before the generators
            were shared were keyed (a recording without ``rng_keys``); None: shared.
    """
    names = () if policy is None else (policy,)
    return _keyed_rng(episode_seed, object_name, regime, tactile, *names), _keyed_rng(
        episode_seed, object_name, estimator, regime, tactile, *names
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
