"""One episode's steps, shared by the env and the evaluation: grasp, pokes, insertion.

Each step moves the world, reads the tactile source, updates the estimator and scores the
estimate against the simulator's truth with the paper's metrics (section VI): ADD over
:data:`ADD_POINTS` object surface points, and the contact point's and contact force's
euclidean errors. The env takes each step from an action; the evaluation
(:mod:`policies.evaluation.runner`) from a policy.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import trimesh

from estimation.geometry.metrics import (
    add_m,
    contact_error_m,
    force_error_n,
    surface_points,
    symmetry_group,
)
from estimation.interface import MAX_IN_HAND_M, Estimate, Estimator, Observation, Scene
from tacgraph_gym.sim.insertion import InsertionResult
from tacgraph_gym.sim.pokes import Poke
from tacgraph_gym.sim.world import Frame, TactileWorld, Truth
from tacgraph_gym.tactile.source import TactileSource

__all__ = ["ADD_POINTS", "EpisodeRunner", "EpisodeStep", "StepErrors", "StepScorer"]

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


class EpisodeRunner:
    """Grasp, pokes and insertion in one world, with the tactile source and the estimator.

    Args:
        world: The simulated world (not closed here).
        source: Turns each frame into the estimator's observation.
        estimator: Reset at the grasp, updated after each poke.
    """

    def __init__(self, world: TactileWorld, source: TactileSource, estimator: Estimator):
        self.world = world
        self.source = source
        self.estimator = estimator
        mesh = world.object.mesh
        self.scene = Scene(object_mesh=mesh, environment_mesh=world.environment.mesh)
        self.scorer = StepScorer(mesh)
        self._tactile_rng: np.random.Generator | None = None
        self._estimate: Estimate | None = None

    def reset(
        self, seed: int, tactile_rng: np.random.Generator, estimator_rng: np.random.Generator
    ) -> EpisodeStep:
        """Grasps anew and resets the estimator with the t = 0 observation.

        Args:
            seed: The world's grasp seed.
            tactile_rng: The tactile source's noise, for this and every later step.
            estimator_rng: The estimator's own generator.
        """
        self._tactile_rng = tactile_rng
        frame = self.world.reset(seed=seed)
        observation = self.source.observe(frame, tactile_rng)
        start = time.perf_counter()
        estimate = self.estimator.reset(self.scene, observation, estimator_rng)
        return self._step(frame, observation, estimate, start)

    def poke(self, poke: Poke) -> EpisodeStep:
        """Makes one poke and updates the estimator with what it felt.

        Raises:
            RuntimeError: Before :meth:`reset`.
        """
        if self._tactile_rng is None:
            raise RuntimeError("EpisodeRunner: poke() before reset(); call reset() first")
        frame = self.world.poke(poke)
        observation = self.source.observe(frame, self._tactile_rng)
        start = time.perf_counter()
        estimate = self.estimator.update(observation)
        return self._step(frame, observation, estimate, start)

    def insert(self) -> InsertionResult:
        """Inserts open loop from the latest rest-pose estimate; the episode ends.

        An estimate that puts the object out of the gripper's reach (beyond
        :data:`~estimation.interface.MAX_IN_HAND_M`: a diverged estimator) is not tried: the
        insertion fails at once, with no force and no depth, as a robot would not move to it.

        Raises:
            RuntimeError: Before :meth:`reset`.
        """
        if self._estimate is None:
            raise RuntimeError("EpisodeRunner: insert() before reset(); call reset() first")
        rest = self._estimate.gripper_T_object_rest
        if not np.linalg.norm(rest[:3, 3]) <= MAX_IN_HAND_M:
            return InsertionResult(success=False, max_force_n=0.0, depth_m=0.0)
        return self.world.insert(rest)

    def _step(
        self, frame: Frame, observation: Observation, estimate: Estimate, start_s: float
    ) -> EpisodeStep:
        update_ms = 1e3 * (time.perf_counter() - start_s)
        self._estimate = estimate
        return EpisodeStep(frame, observation, estimate, update_ms, self.scorer)
