"""The ICP baseline (paper section VI-A): geometric consistency only.

The rest pose comes from the t = 0 point cloud alone: TacGraph's initial particles (the same
grasp-direction heuristic and ICP, called the same way), each refined further by point-to-SDF
Gauss-Newton (:func:`estimation.tacgraph.particles.icp_refine_many`), the best fit kept.
Later steps never move it. When contact is detected, the contact point is the object point
closest to the environment and the contact force is the tactile wrench's force, rotated to
the world (the paper: "we select the point on the object closest to the environment as our
contact point, assigning the predicted force from the tactile model").

The closest-point contact (:func:`closest_point_contact`) is shared with CHSEL, which the
paper labelled the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from estimation.config_checks import check_fields
from estimation.factors.residuals import geometric_consistency_error, huber_residual
from estimation.geometry.metrics import surface_points
from estimation.geometry.sdf import ExactSignedDistance, SdfConfig, SignedDistanceField
from estimation.geometry.se3 import transform_points
from estimation.interface import Estimate, Estimator, Observation, Particle, Scene
from estimation.tacgraph.particles import ParticleConfig, icp_refine_many, initial_particles
from estimation.validate import (
    check_finite,
    check_int,
    check_number,
    check_positive,
    check_positive_int,
)

__all__ = ["Contact", "Icp", "IcpConfig", "closest_point_contact"]


@dataclass(frozen=True)
class IcpConfig:
    """The ICP baseline's settings. SI units.

    Attributes:
        particles: Initial rest-pose particles K (TacGraph's default, same heuristic).
        max_points: ICP uses a random subset of this many observed points (as TacGraph).
        point_sigma_m: Per-point noise; scales the particle weights and the covariance.
        iterations: Damped Gauss-Newton steps per particle after the heuristic's own.
        damping: Levenberg damping, relative to the Gauss-Newton matrix's trace.
        huber_m: Huber threshold of the point residuals (camera clouds have outliers).
        prior_sigma: (rad, m) weak prior on the rest pose that keeps the covariance finite
            along directions the touch leaves open (TacGraph's rest prior).
        object_samples: Object surface samples searched for the contact point.
        object_sdf: Grid settings of the object's SDF (TacGraph's).
        particle: The initial particles' heuristic (TacGraph's).
    """

    particles: int = 16
    max_points: int = 300
    point_sigma_m: float = 1e-3
    iterations: int = 30
    damping: float = 1e-3
    huber_m: float = 1.5e-3
    prior_sigma: tuple[float, float] = (1.0, 0.05)
    object_samples: int = 400
    object_sdf: SdfConfig = field(default_factory=SdfConfig)
    particle: ParticleConfig = field(default_factory=ParticleConfig)

    def __post_init__(self) -> None:
        check_fields(self)  # every field's type (estimation.config_checks)
        for name in ("particles", "max_points", "object_samples"):
            check_positive_int(f"IcpConfig.{name}", getattr(self, name))
        check_int("IcpConfig.iterations", self.iterations, minimum=0)
        for name in ("point_sigma_m", "damping"):
            check_positive(f"IcpConfig.{name}", getattr(self, name))
        check_number("IcpConfig.huber_m", self.huber_m, minimum=0.0)
        if np.any(check_finite("IcpConfig.prior_sigma", self.prior_sigma, (2,)) <= 0):
            raise ValueError("IcpConfig.prior_sigma must be positive")


# ----------------------------------------------------------------------------- shared
class Contact(NamedTuple):
    """An extrinsic contact estimate, world frame.

    Attributes:
        world_p_contact: (3,) m, the contact point.
        world_f_contact: (3,) N, the force on the object.
    """

    world_p_contact: np.ndarray
    world_f_contact: np.ndarray


def closest_point_contact(
    world_T_object: np.ndarray,
    object_p_samples: np.ndarray,
    environment_sdf: ExactSignedDistance,
    observation: Observation,
) -> Contact:
    """The paper's contact label for ICP and CHSEL.

    The contact is the object surface sample closest to (or deepest into) the environment at
    this step, and its force the measured force rotated to the world.

    Args:
        world_T_object: (4, 4) object pose o_t = g_t δ_t o_r.
        object_p_samples: (N, 3) m, object surface samples, object frame.
        environment_sdf: The environment's SDF (world-frame points).
        observation: This step's observation (its grasp wrench, gripper frame).
    """
    world_p = transform_points(world_T_object, object_p_samples)
    index = int(np.argmin(environment_sdf.value(world_p)))
    force = observation.world_T_gripper[:3, :3] @ observation.grasp_wrench[:3]
    return Contact(world_p[index].copy(), force)


# ----------------------------------------------------------------------------- ICP
class Icp(Estimator):
    """The ICP baseline. See the module docstring.

    Args:
        config: Its settings.
    """

    name = "icp"

    def __init__(self, config: IcpConfig = IcpConfig()):
        super().__init__()
        if not isinstance(config, IcpConfig):
            raise ValueError(f"config must be an IcpConfig, got {type(config).__name__}")
        self.config = config

    def _reset(self, scene: Scene, observation: Observation, rng: np.random.Generator) -> Estimate:
        cfg = self.config
        self._environment_sdf = ExactSignedDistance(scene.environment_mesh)
        self._object_samples = surface_points(scene.object_mesh, cfg.object_samples)
        self._t = 0
        object_sdf, points, seeds = initial_particles(
            scene, observation, rng, cfg.particles, cfg.max_points, cfg.object_sdf, cfg.particle
        )
        poses, means = icp_refine_many(
            np.stack([pose for pose, _ in seeds]),
            points,
            object_sdf,
            cfg.iterations,
            cfg.damping,
            cfg.huber_m,
        )
        refined = list(zip(poses, means, strict=True))
        # H = Σ r² / (2σ²), as TacGraph's h1 cost; weights ∝ exp(-H) relative to the best.
        costs = len(points) * means / (2 * cfg.point_sigma_m**2)
        costs = np.where(np.isfinite(costs), costs, np.inf)
        order = np.argsort(costs, kind="stable")
        self._trusted = bool(np.isfinite(costs[order[0]]))
        weights = np.zeros(len(costs))
        if self._trusted:
            finite = np.isfinite(costs)
            weights[finite] = np.exp(-(costs[finite] - costs[order[0]]))
            weights /= weights.sum()
        self._particles = tuple(
            Particle(refined[i][0].copy(), float(costs[i]), float(weights[i])) for i in order
        )
        self._rest_T = refined[order[0]][0]
        self._covariance = self._rest_covariance(points, object_sdf)
        return self._estimate_from(observation)

    def _update(self, observation: Observation) -> Estimate:
        self._t += 1
        return self._estimate_from(observation)

    def _rest_covariance(
        self, points: np.ndarray, object_sdf: SignedDistanceField
    ) -> np.ndarray | None:
        """Gauss-Newton covariance of o_r at the fit (tangent: rotation rad, then m).

        The weak prior keeps the directions the touch leaves open finite.
        """
        cfg = self.config
        residual, jacobian = geometric_consistency_error(self._rest_T, points, object_sdf, True)
        _, jacobian = huber_residual(residual, jacobian, cfg.huber_m)
        assert jacobian is not None  # asked for above
        rotation_sigma, translation_sigma = cfg.prior_sigma
        prior = np.array([rotation_sigma] * 3 + [translation_sigma] * 3) ** -2.0
        information = jacobian.T @ jacobian / cfg.point_sigma_m**2 + np.diag(prior)
        try:
            covariance = np.linalg.inv(information)
        except np.linalg.LinAlgError:
            return None
        return covariance if np.all(np.isfinite(covariance)) else None

    def _estimate_from(self, observation: Observation) -> Estimate:
        world_T_object = observation.world_T_gripper @ observation.in_hand_T @ self._rest_T
        contact = force = None
        if observation.in_contact:
            contact, force = closest_point_contact(
                world_T_object, self._object_samples, self._environment_sdf, observation
            )
        return Estimate(
            gripper_T_object_rest=self._rest_T.copy(),
            world_T_object=world_T_object,
            contact_point_world=contact,
            contact_force_world=force,
            rest_covariance=self._covariance,
            particles=self._particles,
            trusted=self._trusted,
            t=self._t,
        )
