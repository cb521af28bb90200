"""One episode's steps, shared by the env and the evaluation: grasp, pokes, insertion.

Each step moves the world, reads the tactile source, updates the estimator and scores the
estimate against the simulator's truth with the paper's metrics (section VI): ADD over
:data:`ADD_POINTS` object surface points, and the contact point's and contact force's
euclidean errors. The env takes each step from an action; the evaluation
(:mod:`policies.evaluation.runner`) from a policy.
"""

from __future__ import annotations

import time

import numpy as np

from estimation.interface import MAX_IN_HAND_M, Estimate, Estimator, Observation, Scene
from tacgraph_gym.envs.scoring import ADD_POINTS, EpisodeStep, StepErrors, StepScorer
from tacgraph_gym.sim.frame import Frame
from tacgraph_gym.sim.insertion import InsertionResult
from tacgraph_gym.sim.pokes import Poke
from tacgraph_gym.sim.world import TactileWorld
from tacgraph_gym.tactile.source import TactileSource

__all__ = ["ADD_POINTS", "EpisodeRunner", "EpisodeStep", "StepErrors", "StepScorer"]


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
