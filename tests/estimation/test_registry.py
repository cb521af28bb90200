"""Estimators by name: presets of TacGraph, the baselines, unknown names."""

from __future__ import annotations

import pickle

import pytest

from estimation.registry import ESTIMATORS, EstimatorSpec, make_estimator
from estimation.tacgraph.config import TacGraphConfig
from estimation.tacgraph.estimator import TacGraph


def test_registry_builds_tacgraph_and_rejects_unknown_names():
    estimator = make_estimator("tacgraph")
    assert isinstance(estimator, TacGraph) and estimator.name == "tacgraph"
    assert estimator.config == TacGraphConfig()
    with pytest.raises(ValueError, match="tacgraph"):
        make_estimator("kalman")


def test_tacgraph_has_step_control_and_tacgraph_gn_has_not():
    estimator = make_estimator("tacgraph-gn")
    assert isinstance(estimator, TacGraph) and estimator.name == "tacgraph-gn"
    assert estimator.config == TacGraphConfig(step_control=False)


def test_tacgraph_ties_keeps_first_contact_ties_and_tacgraph_does_not():
    assert not make_estimator("tacgraph").config.cull_ties
    estimator = make_estimator("tacgraph-ties")
    assert isinstance(estimator, TacGraph) and estimator.name == "tacgraph-ties"
    assert estimator.config == TacGraphConfig(cull_ties=True)


def test_a_preset_sets_its_fields_over_a_given_config():
    assert make_estimator("tacgraph", config=TacGraphConfig(particles=4)).config.particles == 4
    gn = make_estimator("tacgraph-gn", config=TacGraphConfig(particles=4))
    assert gn.config == TacGraphConfig(particles=4, step_control=False)


def test_specs_pickle_for_the_worker_processes():
    assert pickle.loads(pickle.dumps(ESTIMATORS)) == ESTIMATORS


def test_a_preset_without_its_config_class_is_refused():
    with pytest.raises(ValueError, match="config_target"):
        EstimatorSpec("estimation.tacgraph.estimator:TacGraph", config={"particles": 4})
