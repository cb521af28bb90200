"""Estimators by name, for the command line, the env and the evaluation."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from estimation.interface import Estimator
from estimation.lazy import import_object
from estimation.validate import check_choice


@dataclass(frozen=True)
class EstimatorSpec:
    """What an estimator's name stands for: a class, and for a preset the settings it sets.

    The classes are named ``"module:Class"`` and imported on first use, so an optional
    baseline's dependencies are only needed when it is asked for; a spec pickles, so the
    evaluation's worker processes can build from it.

    Attributes:
        target: ``"module:Class"`` of the estimator.
        config_target: ``"module:Class"`` of its config, for a preset; None where the name
            is the class as it comes.
        config: The config fields that the preset sets, over the config it is given (or the
            default one).
    """

    target: str
    config_target: str | None = None
    config: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        if self.config and self.config_target is None:
            raise ValueError(f"{self.target}: a preset's config needs its config_target")

    def build(self, name: str, **kwargs: Any) -> Estimator:
        """Builds the estimator called ``name``; ``kwargs`` go to its class.

        For a preset, the class gets ``config=`` the ``config`` keyword argument (or the
        default config) with the preset's fields replaced, and its ``name``.
        """
        estimator_class = import_object(self.target)
        if self.config_target is None:
            return estimator_class(**kwargs)
        config = kwargs.pop("config", None)
        if config is None:
            config = import_object(self.config_target)()
        return estimator_class(
            config=dataclasses.replace(config, **self.config), name=name, **kwargs
        )


def _tacgraph(**config: Any) -> EstimatorSpec:
    """TacGraph with ``config``'s fields of ``TacGraphConfig`` set."""
    return EstimatorSpec(
        target="estimation.tacgraph.estimator:TacGraph",
        config_target="estimation.tacgraph.config:TacGraphConfig",
        config=config,
    )


#: name -> how to build it (see :class:`EstimatorSpec`).
ESTIMATORS: dict[str, EstimatorSpec] = {
    "tacgraph": _tacgraph(),
    # Every step is iSAM2's own Gauss-Newton step, as in the paper.
    "tacgraph-gn": _tacgraph(step_control=False),
    # The first contact's ties kept until the second contact.
    "tacgraph-ties": _tacgraph(cull_ties=True),
    "icp": EstimatorSpec("estimation.baselines.icp:Icp"),
    "chsel": EstimatorSpec("estimation.baselines.chsel:Chsel"),
    "scope-v1": EstimatorSpec("estimation.baselines.scope:ScopeV1"),
    "scope-v2": EstimatorSpec("estimation.baselines.scope:ScopeV2"),
}


def make_estimator(name: str, **kwargs: Any) -> Estimator:
    """Builds the estimator called ``name`` (see :data:`ESTIMATORS`).

    Raises:
        ValueError: For an unknown name; the message lists the known ones.
    """
    check_choice("estimator", name, ESTIMATORS)
    return ESTIMATORS[name].build(name, **kwargs)
