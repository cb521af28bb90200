"""The SCOPE baselines (v1, v2): an episode, determinism, the paper's settings, bad configs."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.baselines.scope import SCOPE_V2, Scope, ScopeConfig, ScopeV1, ScopeV2
from estimation.registry import make_estimator


def test_scope_runs_an_episode_and_resolves_a_wrong_start(episode, run_estimator, step_adds):
    """Seed 0 of the wrench is a wrong start, over 20 mm off (the t = 0 cloud leaves the pose
    along the fingers open), and SCOPE's pokes at least halve its error. A start this far off
    is chosen because SCOPE's random-walk moves drift by a few millimetres: from a start
    already that close they need not improve it, so the improvement is asserted where there
    is something to resolve."""
    scene, frames, observations = episode("wrench", seed=0)
    estimates = run_estimator(ScopeV1(), scene, observations)
    adds = step_adds(scene, frames, estimates)
    assert all(e.trusted and np.all(np.isfinite(e.world_T_object)) for e in estimates)
    assert adds[0] > 0.02 and adds[-1] < 0.5 * adds[0], [a * 1e3 for a in adds]
    assert len(estimates[0].particles) == 8
    for estimate in estimates[1:]:
        assert estimate.contact_point_world.shape == (3,)
        assert np.isclose(sum(p.weight for p in estimate.particles), 1.0)
        costs = [p.cost for p in estimate.particles]
        assert costs == sorted(costs)
    error = np.linalg.norm(estimates[-1].contact_force_world - frames[-1].truth.contact_force_world)
    assert error < 1.0  # the cone fit recovers the force the tactile wrench implies


def test_scope_is_deterministic_by_seed(wrench, run_estimator):
    scene, _, observations = wrench
    first = run_estimator(ScopeV1(), scene, observations[:2], seed=5)[-1]
    second = run_estimator(ScopeV1(), scene, observations[:2], seed=5)[-1]
    np.testing.assert_array_equal(first.world_T_object, second.world_T_object)
    np.testing.assert_array_equal(first.contact_point_world, second.contact_point_world)


def test_registry_builds_both_scopes_with_the_papers_settings():
    v1, v2 = make_estimator("scope-v1"), make_estimator("scope-v2")
    assert isinstance(v1, ScopeV1) and isinstance(v2, ScopeV2)
    assert (v1.config.pose_particles, v1.config.contact.particles, v1.config.iterations) == (
        8,
        30,
        3,
    )
    assert v2.config == SCOPE_V2
    assert (v2.config.pose_particles, v2.config.contact.particles, v2.config.iterations) == (
        64,
        200,
        20,
    )
    assert (v1.name, v2.name) == ("scope-v1", "scope-v2")


def test_bad_configs_and_misuse_are_refused(wrench):
    for build, message in [
        (lambda: ScopeConfig(pose_particles=0), "pose_particles"),
        (lambda: ScopeConfig(temperature=-1.0), "temperature"),
        (lambda: Scope(config="v1"), "ScopeConfig"),
    ]:
        with pytest.raises(ValueError, match=message):
            build()
    _, _, observations = wrench
    with pytest.raises(RuntimeError, match="reset"):
        ScopeV1().update(observations[1])
