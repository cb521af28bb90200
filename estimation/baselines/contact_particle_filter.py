"""The contact particle filter (Manuelli & Tedrake, IROS 2016), as SCOPE runs it.

Where on a held object does a single extrinsic contact act, given the wrench it causes at the
grasp? Each contact particle is a point on the object's surface. Its measurement model asks
how well a force inside the friction cone at that point explains the measured grasp wrench:
the force is a non-negative combination of the cone's edge rays, so the best fit is a
non-negative least-squares problem (``scipy.optimize.nnls``) in the whitened wrench space, and
its residual χ² scores the particle. The motion model moves each particle a small random step
and snaps it back onto the surface; resampling is low-variance. Settings after SCOPE
(MMintLab/scope, ``config/scope.yaml``): μ = 0.4, 8 cone rays, 5 mm steps, and its tempering of
the likelihood (``exp(-0.5 · loss / 10)`` with loss = χ²/2, i.e. ``exp(-χ² / 40)``).

Everything is batched over B pose hypotheses (the pose particles of SCOPE), each with its own
contact particles: arrays carry a leading (B,) axis.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import trimesh
from scipy.optimize import nnls
from scipy.spatial import cKDTree

from estimation.config_checks import check_fields
from estimation.validate import (
    check_finite,
    check_int,
    check_number,
    check_positive,
    check_positive_int,
)

__all__ = [
    "ContactFit",
    "ContactParticleFilter",
    "ContactParticleFilterConfig",
    "ObjectSurface",
    "fit_cone_wrench",
    "low_variance_resample",
    "object_surface",
]


@dataclass(frozen=True)
class ContactParticleFilterConfig:
    """Settings of the contact particle filter. SI units.

    Attributes:
        particles: Contact particles per pose hypothesis.
        friction_coefficient: μ of the friction cone (SCOPE: 0.4).
        cone_rays: Edge rays of the polyhedral friction cone (SCOPE: 8).
        step_m: Motion model: a uniform step in [-step_m, step_m] per axis, then the nearest
            surface sample (SCOPE: 5 mm).
        force_sigma_n: Whitening of the wrench's force rows (measurement noise plus model error).
        torque_sigma_nm: Whitening of its torque rows.
        temperature: Weights are exp(-χ² / (2 · temperature)) (SCOPE's QP_scaler 10 and spread
            0.5 give 20).
        surface_samples: Points on the object surface the particles live on.
    """

    particles: int = 30
    friction_coefficient: float = 0.4
    cone_rays: int = 8
    step_m: float = 0.005
    force_sigma_n: float = 0.3
    torque_sigma_nm: float = 0.006
    temperature: float = 20.0
    surface_samples: int = 2000

    def __post_init__(self) -> None:
        check_fields(self)  # every field's type (estimation.config_checks)
        for name in ("particles", "surface_samples"):
            check_positive_int(f"ContactParticleFilterConfig.{name}", getattr(self, name))
        check_int("ContactParticleFilterConfig.cone_rays", self.cone_rays, minimum=3)
        for name in ("step_m", "force_sigma_n", "torque_sigma_nm", "temperature"):
            check_positive(f"ContactParticleFilterConfig.{name}", getattr(self, name))
        check_number(
            "ContactParticleFilterConfig.friction_coefficient",
            self.friction_coefficient,
            minimum=0.0,
        )


@dataclass(frozen=True, eq=False)
class ObjectSurface:
    """Where contact particles live: surface samples of the object, object frame.

    Attributes:
        object_p_points: (S, 3) m, points on the surface.
        object_n_normals: (S, 3) outward unit normals there.
        object_f_rays: (S, R, 3) unit edge rays of each point's friction cone: directions a
            contact force on the object may take (into the object, within μ of -normal).
        tree: KD-tree of the points, for the motion model's snap to the surface.
    """

    object_p_points: np.ndarray
    object_n_normals: np.ndarray
    object_f_rays: np.ndarray
    tree: cKDTree


def object_surface(
    mesh: trimesh.Trimesh, config: ContactParticleFilterConfig = ContactParticleFilterConfig()
) -> ObjectSurface:
    """Samples the object's surface (area-uniform, fixed seed) and builds its friction cones."""
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError("mesh must be a non-empty trimesh.Trimesh")
    points, faces = mesh.sample(config.surface_samples, return_index=True, seed=0)
    points = np.asarray(points, float)
    normals = np.asarray(mesh.face_normals[faces], float)
    # Tangent basis per normal: any vector not parallel to n, crossed with n.
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    tangent_1 = np.cross(normals, helper)
    tangent_1 /= np.linalg.norm(tangent_1, axis=1, keepdims=True)
    tangent_2 = np.cross(normals, tangent_1)
    angles = 2 * np.pi * np.arange(config.cone_rays) / config.cone_rays
    mu = config.friction_coefficient
    rays = (
        -normals[:, None, :]
        + mu * np.cos(angles)[None, :, None] * tangent_1[:, None, :]
        + mu * np.sin(angles)[None, :, None] * tangent_2[:, None, :]
    )
    rays /= np.linalg.norm(rays, axis=2, keepdims=True)
    return ObjectSurface(points, normals, rays, cKDTree(points))


class ContactFit(NamedTuple):
    """One measurement of contact particles.

    Attributes:
        chi2: (B, n) whitened squared residual of each particle's best cone force.
        gripper_f_contacts: (B, n, 3) N, that force on the object, gripper frame.
        weights: (B, n) normalised weights per pose hypothesis, ∝ exp(-χ² / (2 T)).
    """

    chi2: np.ndarray
    gripper_f_contacts: np.ndarray
    weights: np.ndarray


def fit_cone_wrench(
    gripper_p_contacts: np.ndarray,
    gripper_f_rays: np.ndarray,
    grasp_wrench: np.ndarray,
    force_sigma_n: float,
    torque_sigma_nm: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Best force inside each contact's friction cone for a measured grasp wrench.

    Solves min_α≥0 |W (Σ_k α_k [r_k; p × r_k] - w)|² per contact (NNLS over the cone rays), with
    W = diag(1/σ_f ×3, 1/σ_τ ×3), the wrench taken about the gripper origin (the grasp wrench's
    convention: force on the object, then torque).

    Args:
        gripper_p_contacts: (N, 3) m, contact points, gripper frame.
        gripper_f_rays: (N, R, 3) unit cone rays at each, gripper frame.
        grasp_wrench: (6,) [N, N·m] measured grasp wrench, gripper frame.
        force_sigma_n: Whitening sigma of the force rows, N.
        torque_sigma_nm: Whitening sigma of the torque rows, N·m.

    Returns:
        (N,) χ² of the fits and (N, 3) N fitted forces, gripper frame.
    """
    points = check_finite("gripper_p_contacts", gripper_p_contacts, (-1, 3))
    rays = check_finite("gripper_f_rays", gripper_f_rays, (len(points), -1, 3))
    wrench = check_finite("grasp_wrench", grasp_wrench, (6,))
    whitening = np.array([1 / force_sigma_n] * 3 + [1 / torque_sigma_nm] * 3)
    torques = np.cross(points[:, None, :], rays)  # (N, R, 3)
    basis = np.concatenate([rays, torques], axis=2) * whitening  # (N, R, 6)
    target = wrench * whitening
    chi2 = np.empty(len(points))
    alphas = np.empty(rays.shape[:2])
    for i in range(len(points)):
        alphas[i], residual = nnls(basis[i].T, target)
        chi2[i] = residual**2
    forces = np.einsum("nr,nrk->nk", alphas, rays)
    return chi2, forces


class ContactParticleFilter:
    """Contact particles on one object's surface, for B pose hypotheses at once.

    The filter's state is an index array (B, n) into :attr:`surface` (each row the contact
    particles of one pose hypothesis); every method takes and returns it, so a caller that
    resamples its pose hypotheses just indexes the rows.

    Args:
        surface: The object's surface samples (see :func:`object_surface`).
        config: The filter's settings.
    """

    def __init__(
        self,
        surface: ObjectSurface,
        config: ContactParticleFilterConfig = ContactParticleFilterConfig(),
    ):
        if not isinstance(surface, ObjectSurface):
            raise ValueError("surface must be an ObjectSurface (see object_surface)")
        self.surface = surface
        self.config = config

    def initial(self, batch: int, rng: np.random.Generator) -> np.ndarray:
        """(batch, n) particles drawn uniformly from the surface samples.

        Without replacement within a row where there are enough samples.
        """
        count = len(self.surface.object_p_points)
        replace = self.config.particles > count
        return np.stack(
            [rng.choice(count, self.config.particles, replace=replace) for _ in range(batch)]
        )

    def move(self, indices: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Motion model: a uniform random step per axis, snapped to the nearest sample."""
        step = self.config.step_m
        moved = self.surface.object_p_points[indices] + rng.uniform(
            -step, step, (*indices.shape, 3)
        )
        _, nearest = self.surface.tree.query(moved.reshape(-1, 3))
        return nearest.reshape(indices.shape)

    def measure(
        self, indices: np.ndarray, gripper_T_objects: np.ndarray, grasp_wrench: np.ndarray
    ) -> ContactFit:
        """Measurement model: each particle's cone fit to the grasp wrench, and its weight.

        The fit is :func:`fit_cone_wrench`'s.

        Args:
            indices: (B, n) the particles.
            gripper_T_objects: (B, 4, 4) object pose in the gripper frame per hypothesis
                (δ_t · o_r).
            grasp_wrench: (6,) [N, N·m] measured grasp wrench, gripper frame.
        """
        rotations = gripper_T_objects[:, :3, :3]
        points = np.einsum("bij,bnj->bni", rotations, self.surface.object_p_points[indices])
        points += gripper_T_objects[:, None, :3, 3]
        rays = np.einsum("bij,bnrj->bnri", rotations, self.surface.object_f_rays[indices])
        chi2, forces = fit_cone_wrench(
            points.reshape(-1, 3),
            rays.reshape(-1, rays.shape[2], 3),
            grasp_wrench,
            self.config.force_sigma_n,
            self.config.torque_sigma_nm,
        )
        chi2 = chi2.reshape(indices.shape)
        log_weights = -(chi2 - chi2.min(axis=1, keepdims=True)) / (2 * self.config.temperature)
        weights = np.exp(log_weights)
        weights /= weights.sum(axis=1, keepdims=True)
        return ContactFit(chi2, forces.reshape((*indices.shape, 3)), weights)

    def step(
        self,
        indices: np.ndarray,
        gripper_T_objects: np.ndarray,
        grasp_wrench: np.ndarray,
        rng: np.random.Generator,
    ) -> tuple[np.ndarray, ContactFit]:
        """One filter step: move, measure, resample.

        Args:
            indices: (B, n) the particles.
            gripper_T_objects: (B, 4, 4) object pose in the gripper frame per hypothesis.
            grasp_wrench: (6,) [N, N·m] measured grasp wrench, gripper frame.
            rng: Draws the motion.

        Returns:
            The moved particles (B, n) the fit scored, and the fit; resample with
            :meth:`resample` (the caller may still want the scored set).

        Raises:
            ValueError: For a non-finite wrench or pose, or indices of another batch.
        """
        check_finite("grasp_wrench", grasp_wrench, (6,))
        gripper_T_objects = check_finite("gripper_T_objects", gripper_T_objects, (-1, 4, 4))
        if indices.ndim != 2 or len(indices) != len(gripper_T_objects):
            raise ValueError(
                f"indices must be (B, n) with B = {len(gripper_T_objects)} pose hypotheses, "
                f"got shape {indices.shape}"
            )
        moved = self.move(indices, rng)
        return moved, self.measure(moved, gripper_T_objects, grasp_wrench)

    def resample(
        self, indices: np.ndarray, fit: ContactFit, rng: np.random.Generator
    ) -> np.ndarray:
        """Low-variance resampling of every (B, n) row by its weights."""
        return np.stack(
            [
                row[low_variance_resample(weights, rng)]
                for row, weights in zip(indices, fit.weights, strict=True)
            ]
        )


def low_variance_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices drawn by systematic (low-variance) resampling.

    Thrun et al., Probabilistic Robotics, table 4.4: one uniform offset, n evenly spaced
    pointers into the weights' CDF.

    Args:
        weights: (n,) non-negative, not all zero.
        rng: Draws the offset.
    """
    weights = check_finite("weights", weights, (-1,))
    total = weights.sum()
    if len(weights) == 0 or np.any(weights < 0) or total <= 0:
        raise ValueError("weights must be non-negative with a positive sum")
    count = len(weights)
    pointers = (rng.uniform(0.0, 1.0 / count) + np.arange(count) / count) * total
    return np.minimum(np.searchsorted(np.cumsum(weights), pointers, side="right"), count - 1)
