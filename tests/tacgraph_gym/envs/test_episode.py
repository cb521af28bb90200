"""The episode steps the env and the evaluation share: order, timing, scoring."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.geometry.metrics import add_m, contact_error_m, force_error_n
from estimation.interface import Estimate
from estimation.registry import make_estimator
from estimation.tacgraph.config import TacGraphConfig
from tacgraph_gym.envs.episode import ADD_POINTS, EpisodeRunner, StepScorer
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.sim.world import TactileWorld, WorldConfig
from tacgraph_gym.tactile.oracle import OracleTactileSource


@pytest.fixture(scope="module")
def runner():
    with TactileWorld(WorldConfig(object="wrench")) as world:
        estimator = make_estimator("tacgraph", config=TacGraphConfig(particles=2))
        yield EpisodeRunner(world, OracleTactileSource(), estimator)


def test_a_poke_or_an_insertion_before_reset_is_refused(runner):
    fresh = EpisodeRunner(runner.world, runner.source, runner.estimator)
    with pytest.raises(RuntimeError, match="reset"):
        fresh.poke(PAPER_POKES[0])
    with pytest.raises(RuntimeError, match="reset"):
        fresh.insert()


def test_each_step_is_scored_against_its_own_truth(runner):
    scorer = runner.scorer
    assert scorer.object_points.shape == (ADD_POINTS, 3)
    steps = [runner.reset(3, np.random.default_rng(0), np.random.default_rng(1))]
    steps.append(runner.poke(PAPER_POKES[0]))
    assert [step.frame.t for step in steps] == [0, 1]
    for step in steps:
        truth, estimate = step.frame.truth, step.estimate
        want = add_m(
            scorer.object_points, estimate.world_T_object, truth.world_T_object, scorer.symmetries
        )
        assert step.errors.add_mm == 1e3 * want
        assert step.update_ms > 0.0
    # No contact at the rest grasp, so nothing to score; the paper's first poke touches.
    assert steps[0].errors.contact_error_mm is None and steps[0].errors.force_error_n is None
    truth, estimate = steps[1].frame.truth, steps[1].estimate
    contact_m = contact_error_m(estimate.contact_point_world, truth.contact_point_world)
    assert steps[1].errors.contact_error_mm == 1e3 * contact_m
    force_n = force_error_n(estimate.contact_force_world, truth.contact_force_world)
    assert steps[1].errors.force_error_n == force_n
    insertion = runner.insert()
    assert isinstance(insertion.success, bool) and np.isfinite(insertion.depth_m)


def test_the_scorer_gives_zero_for_the_truth(runner):
    step = runner.reset(4, np.random.default_rng(0), np.random.default_rng(1))
    truth = step.frame.truth
    perfect = Estimate(
        gripper_T_object_rest=truth.gripper_T_object_rest,
        world_T_object=truth.world_T_object,
        contact_point_world=None,
        contact_force_world=None,
        rest_covariance=None,
    )
    errors = StepScorer(runner.world.object.mesh).score(truth, perfect)
    assert errors.add_mm == pytest.approx(0.0, abs=1e-9)
    assert errors.contact_error_mm is None and errors.force_error_n is None
