"""Estimators by name, for the command line, the env and the evaluation."""

from __future__ import annotations

from estimation.interface import Estimator
from estimation.lazy import import_object

#: name -> "module:Class". Imported on first use, so an optional baseline's dependencies
#: are only needed when it is asked for.
ESTIMATORS: dict[str, str] = {
    "tacgraph": "estimation.tacgraph.estimator:TacGraph",
    "tacgraph-gn": "estimation.tacgraph.estimator:TacGraphGN",
    "tacgraph-ties": "estimation.tacgraph.estimator:TacGraphTies",
    "icp": "estimation.baselines.icp:Icp",
    "chsel": "estimation.baselines.chsel:Chsel",
    "scope-v1": "estimation.baselines.scope:ScopeV1",
    "scope-v2": "estimation.baselines.scope:ScopeV2",
}


def make_estimator(name: str, **kwargs) -> Estimator:
    """Builds the estimator called ``name`` (see :data:`ESTIMATORS`).

    Raises:
        ValueError: For an unknown name; the message lists the known ones.
    """
    if name not in ESTIMATORS:
        raise ValueError(f"unknown estimator {name!r}; choose one of {', '.join(ESTIMATORS)}")
    return import_object(ESTIMATORS[name])(**kwargs)
