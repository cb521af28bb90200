"""An estimate scored against the truth with the paper's metrics (section VI).

ADD over :data:`ADD_POINTS` object surface points (up to the object's symmetries), and the
contact point's and contact force's euclidean errors. Plain arrays and meshes, importing no
simulator, so a recording replayed elsewhere is scored as the simulator's loop scores it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import NamedTuple

import trimesh

from estimation.geometry.metrics import (
    add_m,
    contact_error_m,
    force_error_n,
    surface_points,
    symmetry_group,
)
from estimation.interface import Estimate, Observation
from tacgraph_gym.sim.frame import Frame, Truth

__all__ = ["ADD_POINTS", "EpisodeStep", "StepErrors", "StepScorer"]


#: Object surface points of the ADD metric (the paper uses 1000).
ADD_POINTS = 1000


class StepErrors(NamedTuple):
    """An estimate's errors against the truth at one step.

    Attributes:
        add_mm: ADD of the estimated object pose o_t, mm, over the closest pose that a
            symmetry of the object makes equivalent.
        contact_error_mm: Contact point error, mm; None where the truth or the estimate has
            no contact.
        force_error_n: Contact force error, N; None likewise.
    """

    add_mm: float
    contact_error_mm: float | None
    force_error_n: float | None


class StepScorer:
    """Scores estimates of one object against the simulator's truth.

    Args:
        object_mesh: The object's surface, object frame, m; its :data:`ADD_POINTS` points
            and its rotational symmetries are computed once here.
    """

    def __init__(self, object_mesh: trimesh.Trimesh):
        self.object_points = surface_points(object_mesh, ADD_POINTS)
        # ADD is taken over the closest equivalent pose: a symmetric object's pose is only
        # defined up to its symmetries.
        self.symmetries = symmetry_group(object_mesh)

    def score(self, truth: Truth, estimate: Estimate) -> StepErrors:
        """The errors of ``estimate`` against ``truth`` (the same step's)."""
        add = add_m(
            self.object_points, estimate.world_T_object, truth.world_T_object, self.symmetries
        )
        contact_m = contact_error_m(estimate.contact_point_world, truth.contact_point_world)
        force_n = force_error_n(estimate.contact_force_world, truth.contact_force_world)
        return StepErrors(
            add_mm=1e3 * float(add),
            contact_error_mm=None if contact_m is None else 1e3 * float(contact_m),
            force_error_n=None if force_n is None else float(force_n),
        )


@dataclass(frozen=True)
class EpisodeStep:
    """One step of an episode: what the world gave, what the estimator made of it.

    Attributes:
        frame: The world's frame (the reading and the truth behind it).
        observation: The tactile source's observation of it (the estimator's input).
        estimate: The estimator's output.
        update_ms: Wall time of the estimator's reset (t = 0) or update, ms.
        scorer: Scores the estimate against the frame's truth, for :attr:`errors`.
    """

    frame: Frame
    observation: Observation
    estimate: Estimate
    update_ms: float
    scorer: StepScorer = field(repr=False)

    @functools.cached_property
    def errors(self) -> StepErrors:
        """The estimate scored against the frame's truth, computed when first read.

        Scoring costs a few ms an object, up to 25 ms for one with many symmetries (the
        cylinder's 64): a training loop that never reads it never pays for it.
        """
        return self.scorer.score(self.frame.truth, self.estimate)
