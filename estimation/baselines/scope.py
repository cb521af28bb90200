"""SCOPE (Sipos & Fazeli, RSS 2023): a dual particle filter over pose and contact.

Pose particles are rest-pose hypotheses o_r^k, drawn from TacGraph's initialisation (the same
grasp-direction heuristic and ICP, called the same way). Each carries its own contact particle
filter (:mod:`estimation.baselines.contact_particle_filter`, Manuelli & Tedrake) over the object's
surface. Every update runs ``iterations`` rounds of

1. ``contact_steps`` contact-filter steps per pose particle: move, fit the measured grasp
   wrench with a friction-cone force at each contact particle, resample (each update is a new
   poke, so its contact particles start afresh, uniform on the surface, as SCOPE's do);
2. scoring each pose particle by non-penetration (the environment SDF of its object samples)
   and by its contact particles: their wrench fit and their distance to the environment, both
   averaged under the contact filter's weights;
3. low-variance resampling of the pose particles (a duplicated one keeps a copy of its contact
   particles) and SCOPE's motion model: a random rotation about the closing axis (gripper y)
   and a translation in the fingers' plane (gripper x, z), of at most 2.5° and 2.5 mm, redrawn
   until the object still touches both pads (SCOPE's check that it stays in the grasp).

As in the paper, the environment is fixed (SCOPE's second, environment-pose filter is dropped)
and the grasp wrench comes from the tactile source in place of an F/T sensor; SCOPE uses no
geometric consistency after the initialisation. The estimate is the best-scored pose particle
of the last round, with its most likely contact and fitted force.

Departures from MMintLab/scope, each for this setting: (a) SCOPE's bimanual "contact score"
(the distance between the two arms' contact particles) becomes the distance of the contact
particles to the known environment, and its "alignment score" (opposite forces on the two
objects) has no counterpart with a fixed environment, so it is dropped; (b) its penetration
count with an allowance becomes a smooth sum of squared penetration depths; (c) its contact
filter restarts from scratch for 30 steps in every pose iteration; here it starts afresh once
per update and persists across that update's iterations (``contact_steps`` per iteration: 30
steps per update for v1, 40 for v2), which is the paper's dual filter at a cost the evaluation
can afford (v2 as SCOPE runs it takes millions of cone fits per update).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from estimation.baselines.contact_particle_filter import (
    ContactFit,
    ContactParticleFilter,
    ContactParticleFilterConfig,
    low_variance_resample,
    object_surface,
)
from estimation.config_checks import check_fields
from estimation.geometry.metrics import surface_points
from estimation.geometry.sdf import ExactSignedDistance, SdfConfig
from estimation.geometry.se3 import transform_points
from estimation.interface import Estimate, Estimator, Observation, Particle, Scene
from estimation.tacgraph.particles import ParticleConfig, initial_particles
from estimation.validate import check_number, check_positive, check_positive_int

__all__ = ["SCOPE_V1", "SCOPE_V2", "Scope", "ScopeConfig", "ScopeV1", "ScopeV2"]


@dataclass(frozen=True)
class ScopeConfig:
    """SCOPE's settings (defaults: the paper's v1). SI units.

    Attributes:
        pose_particles: Rest-pose particles (v1: 8, v2: 64).
        contact: The contact particle filter of each pose particle (v1: 30, v2: 200).
        iterations: Pose-filter rounds per update (v1: 3, v2: 20).
        contact_steps: Contact-filter steps per pose particle per round (v1: 10, v2: 2).
        rotation_step_rad: Motion model: uniform rotation about gripper y in ± this (SCOPE's
            ``opp_rot_deg`` 2.5°), about the object's centre of mass.
        translation_step_m: Motion model: uniform translation along gripper x and z in ± this
            (SCOPE's ``opp_trans`` 2.5 mm).
        grasp_tolerance_m: A moved particle is valid when the object's surface is within this
            of each pad's contact centre (the t = 0 cloud's centroid per pad; SCOPE: 1 mm of
            the fingertip's centre).
        grasp_tries: Draws per particle before it keeps its pose.
        penetration_sigma_m: Non-penetration score: Σ min(0, SDF_env)² / (2σ²) over samples.
        contact_sigma_m: Contact score: E_w[SDF_env(c)²] / (2σ²) over the contact particles.
        temperature: Pose weights ∝ exp(-score / temperature) (SCOPE's spread 0.5 gives 2).
        object_samples: Object surface samples for the penetration score.
        max_points: The initialisation uses a random subset of this many observed points.
        object_sdf: Grid settings of the object's SDF (the initialisation's ICP).
        particle: The initialisation's heuristic (TacGraph's).
    """

    pose_particles: int = 8
    contact: ContactParticleFilterConfig = field(
        default_factory=lambda: ContactParticleFilterConfig(particles=30)
    )
    iterations: int = 3
    contact_steps: int = 10
    rotation_step_rad: float = float(np.deg2rad(2.5))
    translation_step_m: float = 0.0025
    grasp_tolerance_m: float = 0.001
    grasp_tries: int = 50
    penetration_sigma_m: float = 1e-3
    contact_sigma_m: float = 1e-3
    temperature: float = 2.0
    object_samples: int = 400
    max_points: int = 300
    object_sdf: SdfConfig = field(default_factory=SdfConfig)
    particle: ParticleConfig = field(default_factory=ParticleConfig)

    def __post_init__(self) -> None:
        check_fields(self)  # every field's type (estimation.config_checks)
        for name in (
            "pose_particles",
            "iterations",
            "contact_steps",
            "object_samples",
            "grasp_tries",
        ):
            check_positive_int(f"ScopeConfig.{name}", getattr(self, name))
        if not isinstance(self.contact, ContactParticleFilterConfig):
            raise ValueError("ScopeConfig.contact must be a ContactParticleFilterConfig")
        for name in ("penetration_sigma_m", "contact_sigma_m", "temperature", "grasp_tolerance_m"):
            check_positive(f"ScopeConfig.{name}", getattr(self, name))
        for name in ("rotation_step_rad", "translation_step_m"):
            check_number(f"ScopeConfig.{name}", getattr(self, name), minimum=0.0)


#: The paper's two versions (section VI-A).
SCOPE_V1 = ScopeConfig()
SCOPE_V2 = ScopeConfig(
    pose_particles=64,
    contact=ContactParticleFilterConfig(particles=200),
    iterations=20,
    contact_steps=2,
)


class Scope(Estimator):
    """The SCOPE baseline. See the module docstring.

    Args:
        config: Its settings.
    """

    name = "scope"

    def __init__(self, config: ScopeConfig = SCOPE_V1):
        super().__init__()
        if not isinstance(config, ScopeConfig):
            raise ValueError(f"config must be a ScopeConfig, got {type(config).__name__}")
        self.config = config

    # ------------------------------------------------------------------------- reset
    def _reset(self, scene: Scene, observation: Observation, rng: np.random.Generator) -> Estimate:
        cfg = self.config
        self._rng = rng
        self._environment_sdf = ExactSignedDistance(scene.environment_mesh)
        self._object_samples = surface_points(scene.object_mesh, cfg.object_samples)
        self._center_object = np.asarray(scene.object_mesh.center_mass, float)
        self._filter = ContactParticleFilter(
            object_surface(scene.object_mesh, cfg.contact), cfg.contact
        )
        self._t = 0

        self._object_sdf, points, seeds = initial_particles(
            scene, observation, rng, cfg.pose_particles, cfg.max_points, cfg.object_sdf,
            cfg.particle,
        )  # fmt: skip
        # The grasp check uses the tactile points alone (a camera cloud is not on the pads).
        tactile = observation.points_gripper
        pads = [tactile[tactile[:, 1] < 0], tactile[tactile[:, 1] >= 0]]
        self._pad_centers = np.array([pad.mean(axis=0) for pad in pads if len(pad)]).reshape(-1, 3)
        poses = np.stack([pose for pose, _ in seeds])
        if len(poses) < cfg.pose_particles:
            # The heuristic found fewer distinct candidates: fill up with perturbed copies of
            # the best ones, as resampling would.
            extra = np.arange(cfg.pose_particles - len(poses)) % len(poses)
            poses = np.concatenate([poses, self._perturb(poses[extra])])
        self._rest_T = poses  # (K, 4, 4)
        self._contacts = self._filter.initial(len(poses), rng)
        costs = np.zeros(len(poses))
        costs[: len(seeds)] = [cost for _, cost in seeds]
        costs[len(seeds) :] = max(cost for _, cost in seeds)
        self._listing = self._particles(poses, costs, np.full(len(poses), 1 / len(poses)))
        self._best = (poses[0].copy(), None, None)
        self._trusted = True
        return self._estimate_from(observation)

    # ------------------------------------------------------------------------- update
    def _update(self, observation: Observation) -> Estimate:
        cfg = self.config
        self._t += 1
        if observation.in_contact:  # a new poke: its contact is anywhere on the surface
            self._contacts = self._filter.initial(len(self._rest_T), self._rng)
        for _ in range(cfg.iterations):
            scores, contact = self._score(observation)
            finite = np.isfinite(scores)
            self._trusted = bool(finite.any())
            if not self._trusted:
                break
            weights = np.zeros(len(scores))
            weights[finite] = np.exp(-(scores[finite] - scores[finite].min()) / cfg.temperature)
            weights /= weights.sum()
            best = int(np.argmin(np.where(finite, scores, np.inf)))
            self._best = (self._rest_T[best].copy(), *self._contact_of(best, contact, observation))
            self._listing = self._particles(self._rest_T, scores, weights)
            chosen = low_variance_resample(weights, self._rng)
            self._rest_T = self._perturb(self._rest_T[chosen])
            self._contacts = self._contacts[chosen]
        return self._estimate_from(observation)

    def _score(
        self, observation: Observation
    ) -> tuple[np.ndarray, tuple[np.ndarray, ContactFit] | None]:
        """Each pose particle's score (lower is better) at this step.

        On a contact step, the contact filters step first.

        Returns:
            (K,) scores, and the contact filters' last fit (None without contact).
        """
        cfg = self.config
        hand_T = observation.in_hand_T
        world_T_hand = observation.world_T_gripper @ hand_T
        world_T_objects = world_T_hand @ self._rest_T
        count = len(self._rest_T)
        samples = np.einsum("kij,nj->kni", world_T_objects[:, :3, :3], self._object_samples)
        samples += world_T_objects[:, None, :3, 3]
        depth = np.minimum(0.0, self._environment_sdf.value(samples.reshape(-1, 3)))
        scores = (depth.reshape(count, -1) ** 2).sum(axis=1) / (2 * cfg.penetration_sigma_m**2)
        if not observation.in_contact:
            return scores, None
        gripper_T_objects = hand_T @ self._rest_T
        for _ in range(cfg.contact_steps):
            moved, fit = self._filter.step(
                self._contacts, gripper_T_objects, observation.grasp_wrench, self._rng
            )
            self._contacts = self._filter.resample(moved, fit, self._rng)
        object_p = self._filter.surface.object_p_points[moved]  # (K, n, 3)
        world_p = np.einsum("kij,knj->kni", world_T_objects[:, :3, :3], object_p)
        world_p += world_T_objects[:, None, :3, 3]
        distance = self._environment_sdf.value(world_p.reshape(-1, 3)).reshape(moved.shape)
        contact_score = (fit.weights * distance**2).sum(axis=1) / (2 * cfg.contact_sigma_m**2)
        wrench_score = (fit.weights * fit.chi2).sum(axis=1) / 2
        scores = scores + contact_score + wrench_score
        return np.where(np.isfinite(scores), scores, np.inf), (moved, fit)

    def _contact_of(self, k: int, contact, observation: Observation):
        """Pose particle k's most likely contact point and its fitted force, world frame."""
        if contact is None:
            return None, None
        moved, fit = contact
        j = int(np.argmax(fit.weights[k]))
        world_T_object = observation.world_T_gripper @ observation.in_hand_T @ self._rest_T[k]
        point = transform_points(world_T_object, self._filter.surface.object_p_points[moved[k, j]])
        force = observation.world_T_gripper[:3, :3] @ fit.gripper_f_contacts[k, j]
        return point, force

    def _perturb(self, rest_T: np.ndarray) -> np.ndarray:
        """SCOPE's motion model on (K, 4, 4) rest poses, gripper frame.

        A rotation about gripper y through the object's centre of mass and a translation
        along gripper x, z, redrawn until the object still touches both pads (SCOPE's
        validity check: the object surface within ``grasp_tolerance_m`` of each pad's contact
        centre); a particle with no valid draw in ``grasp_tries`` keeps its pose.
        """
        cfg = self.config
        moved = rest_T.copy()
        pending = np.arange(len(rest_T))
        for _ in range(cfg.grasp_tries):
            candidates = self._random_motion(rest_T[pending])
            valid = self._in_grasp(candidates)
            moved[pending[valid]] = candidates[valid]
            pending = pending[~valid]
            if len(pending) == 0:
                break
        return moved

    def _random_motion(self, rest_T: np.ndarray) -> np.ndarray:
        cfg = self.config
        count = len(rest_T)
        angles = self._rng.uniform(-cfg.rotation_step_rad, cfg.rotation_step_rad, count)
        shifts = self._rng.uniform(-cfg.translation_step_m, cfg.translation_step_m, (count, 2))
        rotations = Rotation.from_rotvec(angles[:, None] * np.array([0.0, 1.0, 0.0])).as_matrix()
        centers = np.einsum("kij,j->ki", rest_T[:, :3, :3], self._center_object) + rest_T[:, :3, 3]
        moved = rest_T.copy()
        moved[:, :3, :3] = rotations @ rest_T[:, :3, :3]
        moved[:, :3, 3] = centers + np.einsum("kij,kj->ki", rotations, rest_T[:, :3, 3] - centers)
        moved[:, 0, 3] += shifts[:, 0]
        moved[:, 2, 3] += shifts[:, 1]
        return moved

    def _in_grasp(self, rest_T: np.ndarray) -> np.ndarray:
        """(K,) whether each rest pose keeps the object's surface near every pad's contact centre.

        Near is within ``grasp_tolerance_m``, gripper frame.
        """
        if len(self._pad_centers) == 0:  # no tactile points: nothing to stay in touch with
            return np.ones(len(rest_T), bool)
        # Pad centres in each particle's object frame: R^T (c - t).
        offsets = self._pad_centers[None, :, :] - rest_T[:, None, :3, 3]
        object_p = np.einsum("kji,kpj->kpi", rest_T[:, :3, :3], offsets)
        distance = self._object_sdf.value(object_p.reshape(-1, 3)).reshape(len(rest_T), -1)
        return np.all(np.abs(distance) <= self.config.grasp_tolerance_m, axis=1)

    @staticmethod
    def _particles(rest_T, scores, weights) -> tuple[Particle, ...]:
        order = np.argsort(scores, kind="stable")
        return tuple(Particle(rest_T[i].copy(), float(scores[i]), float(weights[i])) for i in order)

    def _estimate_from(self, observation: Observation) -> Estimate:
        rest_T, contact, force = self._best
        if not observation.in_contact:
            contact = force = None
        return Estimate(
            gripper_T_object_rest=rest_T.copy(),
            world_T_object=observation.world_T_gripper @ observation.in_hand_T @ rest_T,
            contact_point_world=contact,
            contact_force_world=force,
            rest_covariance=None,
            particles=self._listing,
            trusted=self._trusted,
            t=self._t,
        )


class ScopeV1(Scope):
    """SCOPE (v1): 8 pose and 30 contact particles, 3 iterations per update."""

    name = "scope-v1"

    def __init__(self, config: ScopeConfig = SCOPE_V1):
        super().__init__(config)


class ScopeV2(Scope):
    """SCOPE (v2): 64 pose and 200 contact particles, 20 iterations per update."""

    name = "scope-v2"

    def __init__(self, config: ScopeConfig = SCOPE_V2):
        super().__init__(config)
