"""One particle's graph: holding a rejected step, and a redo on the fixed-lag window."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from estimation.tacgraph.config import TacGraphConfig
from estimation.tacgraph.estimator import TacGraph
from estimation.tacgraph.graph import REST, contact_key, force_key

#: One particle, the paper's K exactly (``tie_ratio`` 1: only exact ties past K).
ONE = dict(particles=1, oversample=1, tie_ratio=1.0)


def test_hold_moves_a_particle_only_to_a_lower_cost(wrench_exact):
    """``hold`` (a rejected step) puts a particle at the given values only if their H is
    below its own, and the next step removes the priors that held it there."""
    scene, frames, observations = wrench_exact
    estimator = TacGraph(TacGraphConfig(**ONE))
    estimator.reset(scene, observations[0], np.random.default_rng(0))
    estimator.update(observations[1])
    particle = estimator._particles[0]
    here_T, here_cost = particle.rest_T.copy(), particle.cost
    moved = gtsam.Values(particle.values)
    moved_T = gtsam.Pose3(here_T).compose(gtsam.Pose3(gtsam.Rot3(), np.array([1e-3, 0, 0])))
    moved.update(REST, moved_T)
    moved_cost = particle.isam.getFactorsUnsafe().error(moved)
    assert moved_cost > here_cost
    particle.hold(moved, moved_cost)
    np.testing.assert_array_equal(particle.rest_T, here_T)
    assert particle.cost == here_cost and not particle.pins
    particle.cost = moved_cost + 1.0  # as if a Gauss-Newton step had overshot past it
    particle.hold(moved, moved_cost)
    np.testing.assert_allclose(particle.rest_T, moved_T.matrix(), atol=1e-9)
    assert particle.cost == moved_cost and particle.pins
    pins = list(particle.pins)
    estimator.update(observations[2])
    graph = particle.isam.getFactorsUnsafe()
    assert not any(graph.exists(index) for index in pins)


def test_a_redo_solves_the_window_and_scores_the_whole_graph(wrench_exact):
    """Once steps are folded, LM solves only the factors that bear on o_r (the t = 0 ones,
    the kept steps', the folded Gaussian): the folded steps' contact points and forces are
    not in it. The particle's H after the redo is still the whole graph's H at its values
    (the folded steps' priors included), so it compares with every other particle's."""
    scene, frames, observations = wrench_exact
    estimator = TacGraph(TacGraphConfig(marginalize_lag=2, **ONE))
    estimator.reset(scene, observations[0], np.random.default_rng(0))
    for observation in observations[1:] * 2:  # six pokes' worth of contact steps
        estimator.update(observation)
    particle = estimator._particles[0]
    assert particle.folded is not None and particle.folded_priors
    graph, keys = particle.window()
    kept = {key for step in particle.steps for _, factor in step for key in factor.keys()}
    assert set(keys) == kept | {REST}
    assert contact_key(1) not in keys and force_key(1) not in keys
    assert graph.size() == len(particle.fixed) + sum(map(len, particle.steps)) + 1

    # Redo from a start 2 mm off: LM brings it back, and H is the whole graph's.
    start = gtsam.Values(particle.values)
    off = gtsam.Pose3(particle.rest_T).compose(gtsam.Pose3(gtsam.Rot3(), np.array([2e-3, 0, 0])))
    start.update(REST, off)
    particle.cost = np.inf  # let hold take LM's answer whatever it is
    particle.redo_step(start)
    whole = particle.isam.getFactorsUnsafe()
    pins = set(particle.pins)
    h = sum(
        whole.at(i).error(particle.values)
        for i in range(whole.size())
        if whole.exists(i) and i not in pins
    )
    assert np.isfinite(particle.cost)
    assert particle.cost == pytest.approx(h, rel=1e-6, abs=1e-6)
    assert np.linalg.norm(particle.rest_T[:3, 3] - off.translation()) > 1e-3
