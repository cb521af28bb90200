"""TacGraph: the paper's factor-graph estimator of in-hand pose and extrinsic contact.

The graph (paper eq. 3): one rest-pose variable o_r; the geometric consistency factor h1 of
the t = 0 point cloud; at every later step a non-penetration factor h2; at contact steps a
contact point c_t and force f_t with the contact-kinematics factor h3 and the force-balance
factor h4. Weak priors on o_r, c_t and f_t keep every linear system determined (iSAM2 has no
damping; an unobserved direction would otherwise be singular); they add a negligible cost.
A contact step's h2, h3 and h4 go into the graph as one factor with their residuals stacked
(:func:`~estimation.factors.gtsam_factors.contact_step_factor`): the same cost, one Python call
where there would be three, each costing GTSAM's round trip.

Inference (paper IV-D): rest-pose particles from the grasp-direction heuristic, each refined
by ICP (:mod:`estimation.tacgraph.particles`), each with its own iSAM2 updated incrementally at
every step (:class:`~estimation.tacgraph.graph.ParticleGraph`). Each particle is scored by its
factor-graph cost H; the estimate is the argmin; weights ∝ exp(-H) (relative to the best).

One change to the paper's scheme (``TacGraphConfig.oversample``): t = 0 draws K₀ = 3K
particles (more where many tie: ``TacGraphConfig.tie_ratio``) from a finer grid of the
heuristic, and the first contact step, the first one that can tell them apart, keeps the K
with the lowest H. At t = 0 the touch leaves the rotation about the closing axis and the
position along the fingers open, and every candidate fits the cloud equally well, so choosing
K of them by that fit could leave the true basin out. Which particles are redone, retired and
kept follows :mod:`estimation.tacgraph.schedule`.
"""

from __future__ import annotations

from typing import NamedTuple

import gtsam
import numpy as np

from estimation.factors.gtsam_factors import (
    contact_step_factor,
    geometric_consistency_factor,
    non_penetration_factor,
)
from estimation.geometry.sdf import ExactSignedDistance, SdfConfig, signed_distance_field
from estimation.geometry.se3 import transform_points
from estimation.interface import Estimate, Estimator, Observation, Particle, Scene
from estimation.tacgraph.config import TacGraphConfig
from estimation.tacgraph.graph import REST, ParticleGraph, RedoRequest, contact_key, force_key
from estimation.tacgraph.particles import initial_particles
from estimation.tacgraph.samples import contact_guess, penetration_samples
from estimation.tacgraph.schedule import (
    RedoAction,
    StepCheck,
    best_settled_cost,
    cull_count,
    cull_pending,
    duplicates,
    hopeless,
    rank_for_cull,
    schedule_redos,
)
from estimation.validate import check_rigid_transform

_DEFAULT_CONFIG = TacGraphConfig()


class RedoRecord(NamedTuple):
    """One redo that step control asked for at the last update, and what became of it.

    Attributes:
        particle: The particle.
        check: Why it was asked for (an overshoot or a rise).
        previous_cost: H before the step.
        start_cost: H at the values it was to be redone from.
        step_cost: H after the Gauss-Newton step.
        action: What the schedule did (:class:`~estimation.tacgraph.schedule.RedoAction`).
    """

    particle: ParticleGraph
    check: StepCheck
    previous_cost: float
    start_cost: float
    step_cost: float
    action: RedoAction


class TacGraph(Estimator):
    """The TacGraph estimator (see the module docstring).

    Args:
        config: Its settings.
        name: Its name on the command line and in tables (a registry preset's name).

    Attributes:
        config: Its settings.
        last_redos: What step control did at the last update, one record per requested redo.
    """

    name = "tacgraph"

    def __init__(self, config: TacGraphConfig = _DEFAULT_CONFIG, name: str = "tacgraph"):
        super().__init__()
        if not isinstance(config, TacGraphConfig):
            raise ValueError(
                f"config must be a TacGraphConfig, got {type(config).__name__}: pass "
                "estimator_kwargs={'config': TacGraphConfig(...)}"
            )
        self.config = config
        self.name = name
        self.last_redos: tuple[RedoRecord, ...] = ()

    # ------------------------------------------------------------------------- reset
    def reset(
        self,
        scene: Scene,
        observation: Observation,
        rng: np.random.Generator,
        initial_rest_poses: list[np.ndarray] | None = None,
    ) -> Estimate:
        """Starts an episode; ``initial_rest_poses`` adds known (4, 4) rest poses as particles."""
        self._extra = [
            check_rigid_transform("initial rest pose", p) for p in initial_rest_poses or []
        ]
        return super().reset(scene, observation, rng)

    def _reset(self, scene: Scene, observation: Observation, rng: np.random.Generator) -> Estimate:
        cfg = self.config
        self._environment_sdf = ExactSignedDistance(scene.environment_mesh)
        # Padded past the margin: a sample off this grid is further than the margin from the
        # environment's bounding box, so from the environment.
        voxel_m = cfg.environment_broad_phase_voxel_m
        self._environment_broad_phase = signed_distance_field(
            scene.environment_mesh,
            SdfConfig(voxel_m=voxel_m, padding_m=cfg.penetration_margin_m + 2 * voxel_m),
        )
        self._object_samples, self._area_count = penetration_samples(
            scene.object_mesh, cfg.object_samples, cfg.vertex_samples
        )
        self._contact_prior_noise = gtsam.noiseModel.Isotropic.Sigma(3, cfg.contact_prior_sigma_m)
        self._force_prior_noise = gtsam.noiseModel.Isotropic.Sigma(3, cfg.force_prior_sigma_n)
        self._t = 0
        self.last_redos = ()
        self._object_sdf, points, seeds = initial_particles(
            scene, observation, rng, cfg.particles * cfg.oversample, cfg.max_points,
            cfg.object_sdf, cfg.particle, self._extra,
            cfg.tie_ratio, cfg.particles * cfg.max_oversample,
        )  # fmt: skip
        self._cull_pending = cull_pending(len(seeds), cfg.particles, cfg.oversample)
        self._ties_kept = not self._cull_pending  # the first cull may keep ties, once
        rotation_sigma, translation_sigma = cfg.rest_prior_sigma
        rest_prior_noise = gtsam.noiseModel.Diagonal.Sigmas(
            np.array([rotation_sigma] * 3 + [translation_sigma] * 3)
        )
        self._particles: list[ParticleGraph] = []
        for rest_T, _ in seeds:
            particle = ParticleGraph(rest_T, cfg)
            # Variables: o_r at the particle's pose.
            values = gtsam.Values()
            values.insert(REST, gtsam.Pose3(rest_T))
            # Factors: the prior on o_r, h1 on the cloud, h2 on the samples near the environment.
            factors = gtsam.NonlinearFactorGraph()
            factors.add(gtsam.PriorFactorPose3(REST, gtsam.Pose3(rest_T), rest_prior_noise))
            factors.add(
                geometric_consistency_factor(
                    REST, points, self._object_sdf, cfg.point_sigma_m, cfg.point_huber_k
                )
            )
            _, env_value, _ = self._environment_query(rest_T, observation)
            self._add_penetration(factors, observation, env_value, rest_T)
            # Solver: the particle's iSAM2.
            particle.add(factors, values, foldable=False)
            self._particles.append(particle)
        return self._estimate_from(observation)

    # ------------------------------------------------------------------------- update
    def _update(self, observation: Observation) -> Estimate:
        self._t += 1
        requests: list[tuple[ParticleGraph, RedoRequest]] = []
        for particle in self._particles:
            if not particle.alive:
                continue
            values, factors = self._step(particle, observation)
            if factors.size() == 0:
                continue
            request = particle.add(factors, values)
            if request is not None:
                requests.append((particle, request))
        self._redo(requests)
        self._retire()
        if observation.in_contact and self._cull_pending:
            self._cull()
        return self._estimate_from(observation)

    def _step(
        self, particle: ParticleGraph, observation: Observation
    ) -> tuple[gtsam.Values, gtsam.NonlinearFactorGraph]:
        """One particle's new variables and factors at this step.

        Out of contact: h2 alone. At a contact: c_t at the contact guess and f_t at the
        measured force (world frame), their weak priors, and h2, h3 and h4 as one factor.
        """
        cfg = self.config
        t = self._t
        factors = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        world_p, env_value, env_gradient = self._environment_query(particle.rest_T, observation)
        if not observation.in_contact:
            self._add_penetration(factors, observation, env_value, particle.rest_T)
            return values, factors
        contact0 = contact_guess(
            world_p, env_value, env_gradient, self._area_count, self._environment_sdf
        )
        force0 = observation.world_T_gripper[:3, :3] @ observation.grasp_wrench[:3]
        values.insert(contact_key(t), contact0)
        values.insert(force_key(t), force0)
        factors.add(gtsam.PriorFactorPoint3(contact_key(t), contact0, self._contact_prior_noise))
        factors.add(gtsam.PriorFactorPoint3(force_key(t), force0, self._force_prior_noise))
        factors.add(
            contact_step_factor(
                REST,
                contact_key(t),
                force_key(t),
                observation.world_T_gripper,
                observation.in_hand_T,
                self._near_samples(env_value),
                self._environment_sdf,
                self._object_sdf,
                observation.grasp_wrench,
                (
                    cfg.penetration_sigma_m,
                    cfg.contact_sigma_m,
                    cfg.force_sigma_n,
                    cfg.torque_sigma_nm,
                ),
                rest_T_guess=particle.rest_T,
            )
        )
        return values, factors

    def _redo(self, requests: list[tuple[ParticleGraph, RedoRequest]]) -> None:
        """Step control: carries out the redos the schedule picks (:func:`schedule_redos`).

        While a cull is pending, every requested redo within the margin runs (those steps
        decide which particles survive); after it, ``redo_max_particles`` plus the
        contenders.
        """
        cfg = self.config
        pending = {id(particle) for particle, _ in requests}
        best = best_settled_cost(
            [p.cost for p in self._particles],
            [p.alive and id(p) not in pending for p in self._particles],
        )
        step_costs = [particle.cost for particle, _ in requests]

        def apply(index: int, action: RedoAction) -> float:
            particle, request = requests[index]
            if action is RedoAction.HOLD:
                particle.hold(request.start, request.start_cost)
            else:
                particle.redo_step(request.start)
            return particle.cost

        limit = len(requests) if self._cull_pending else cfg.redo_max_particles
        actions = schedule_redos(
            [request.previous_cost for _, request in requests],
            best,
            limit,
            cfg.contender_redos,
            cfg.redo_cost_margin,
            apply,
        )
        self.last_redos = tuple(
            RedoRecord(
                particle, request.check, request.previous_cost, request.start_cost, cost, action
            )
            for (particle, request), cost, action in zip(requests, step_costs, actions, strict=True)
        )

    def _retire(self) -> None:
        """Stops updating the hopeless particles, then the duplicates (see the schedule)."""
        cfg = self.config
        particles = self._particles
        retire = hopeless(
            [p.cost for p in particles], [p.alive for p in particles], cfg.retire_cost_margin
        )
        for particle, out in zip(particles, retire, strict=True):
            if out:
                particle.alive = False
        live = [p for p in particles if p.alive]
        if live:
            rest_T = np.stack([p.rest_T for p in live])
            for particle, out in zip(
                live, duplicates(rest_T, [p.cost for p in live], cfg.duplicate_m), strict=True
            ):
                if out:
                    particle.alive = False

    def _cull(self) -> None:
        """At a contact step with a cull pending: keeps K particles, dropped ones for good.

        With ``cull_ties``, the first cull also keeps those tied with the K-th, and the next
        contact step culls again to K (:func:`cull_count`).
        """
        cfg = self.config
        particles = self._particles
        order = rank_for_cull([p.cost for p in particles], [p.alive for p in particles])
        ranked = [particles[index] for index in order]
        most = cfg.particles
        if cfg.cull_ties and not self._ties_kept:
            most = cfg.max_oversample * cfg.particles
        keep = cull_count([p.cost for p in ranked], cfg.particles, cfg.cull_tie_margin, most)
        self._particles = ranked[:keep]
        self._ties_kept = True
        self._cull_pending = keep > cfg.particles

    # ------------------------------------------------------------------------- helpers
    def _environment_query(
        self, rest_T: np.ndarray, observation: Observation
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The object samples in the world at this step, and their environment SDF.

        Values and gradients from the broad-phase grid (+inf off it: those samples are
        further than the margin from the environment): what h2's sample selection and the
        contact guess need.
        """
        world_T_object = observation.world_T_gripper @ observation.in_hand_T @ rest_T
        world_p = np.ascontiguousarray(transform_points(world_T_object, self._object_samples))
        value, gradient = self._environment_broad_phase.evaluate_on_grid(world_p)
        return world_p, value, gradient

    def _near_samples(self, env_value: np.ndarray) -> np.ndarray:
        """h2's object samples at this step: those within the margin of the environment."""
        return self._object_samples[env_value < self.config.penetration_margin_m]

    def _add_penetration(
        self,
        factors: gtsam.NonlinearFactorGraph,
        observation: Observation,
        env_value: np.ndarray,
        rest_T: np.ndarray,
    ) -> None:
        """Adds h2 on the samples near the environment, linearised about ``rest_T``."""
        near = self._near_samples(env_value)
        if len(near):
            factors.add(
                non_penetration_factor(
                    REST,
                    observation.world_T_gripper,
                    observation.in_hand_T,
                    near,
                    self._environment_sdf,
                    self.config.penetration_sigma_m,
                    rest_T_guess=rest_T,
                )
            )

    def _estimate_from(self, observation: Observation) -> Estimate:
        """The estimate: the lowest-H particle, every particle's weight ∝ exp(-H)."""
        particles = self._particles
        costs = np.array([p.cost if p.alive else np.inf for p in particles])
        trusted = bool(np.isfinite(costs).any())
        best_index = int(np.argmin(costs)) if trusted else 0
        best = particles[best_index]
        finite = np.isfinite(costs)
        weights = np.zeros(len(particles))
        if trusted:
            weights[finite] = np.exp(-(costs[finite] - costs[best_index]))
            weights /= weights.sum()
        order = np.argsort(costs, kind="stable")
        listing = tuple(
            Particle(particles[i].rest_T.copy(), float(costs[i]), float(weights[i])) for i in order
        )
        rest_T = best.rest_T
        contact = force = None
        if trusted and observation.in_contact and best.values.exists(contact_key(self._t)):
            contact = np.asarray(best.values.atPoint3(contact_key(self._t)), dtype=float)
            force = np.asarray(best.values.atPoint3(force_key(self._t)), dtype=float)
        covariance = None
        if trusted:
            try:
                covariance = np.asarray(best.isam.marginalCovariance(REST))
            except RuntimeError:
                covariance = None
        return Estimate(
            gripper_T_object_rest=rest_T.copy(),
            world_T_object=observation.world_T_gripper @ observation.in_hand_T @ rest_T,
            contact_point_world=contact,
            contact_force_world=force,
            rest_covariance=covariance,
            particles=listing,
            trusted=trusted,
            t=self._t,
        )
