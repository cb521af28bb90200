"""Estimators by name, for the command line, the env and the evaluation."""

from __future__ import annotations

import importlib

from estimation.interface import Estimator

#: name -> "module:Class". Imported on first use, so an optional baseline's dependencies
#: are only needed when it is asked for.
ESTIMATORS: dict[str, str] = {
    "tacgraph": "estimation.tacgraph:TacGraph",
    "tacgraph-gn": "estimation.tacgraph:TacGraphGN",
    "tacgraph-ties": "estimation.tacgraph:TacGraphTies",
    "icp": "estimation.icp:Icp",
    "chsel": "estimation.chsel_estimator:Chsel",
    "scope-v1": "estimation.scope:ScopeV1",
    "scope-v2": "estimation.scope:ScopeV2",
}


def make_estimator(name: str, **kwargs) -> Estimator:
    """Builds the estimator called ``name`` (see :data:`ESTIMATORS`).

    Raises:
        ValueError: For an unknown name; the message lists the known ones.
    """
    if name not in ESTIMATORS:
        raise ValueError(f"unknown estimator {name!r}; choose one of {', '.join(ESTIMATORS)}")
    module_name, class_name = ESTIMATORS[name].split(":")
    return getattr(importlib.import_module(module_name), class_name)(**kwargs)
