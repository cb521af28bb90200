"""TacGraph: the paper's factor-graph estimator of in-hand pose and extrinsic contact.

The graph (paper eq. 3): one rest-pose variable o_r; the geometric consistency factor h1 of
the t = 0 point cloud; at every later step a non-penetration factor h2; at contact steps a
contact point c_t and force f_t with the contact-kinematics factor h3 and the force-balance
factor h4. Weak priors on o_r, c_t and f_t keep every linear system determined (iSAM2 has no
damping; an unobserved direction would otherwise be singular); they add a negligible cost.
A contact step's h2, h3 and h4 go into the graph as one factor with their residuals stacked
(``estimation.factors.residuals.contact_step_factor``): the same cost, one Python call where there were
three (each costs GTSAM's round trip, about as much as h3's arithmetic).

Inference (paper IV-D): K rest-pose particles from the grasp-direction heuristic, each refined
by ICP, each with its own iSAM2 updated incrementally at every step. Each particle is scored by
its factor-graph cost H; the estimate is the argmin; weights ∝ exp(-H) (relative to the best).

One change to the paper's scheme (``TacGraphConfig.oversample``): t = 0 draws K₀ = 3K particles
(more where many tie: ``TacGraphConfig.tie_ratio``) from a finer grid of the heuristic, and the
first contact step, the first one that can tell them apart, keeps the K with the lowest H. At
t = 0 the touch leaves the rotation about the closing axis and the position along the fingers
open, every candidate fits the cloud equally well (their H differ by noise), and choosing K of
them by that fit left the true basin out: the slanted rectangle's estimate then ended in its
half-turned twin, 28 mm off.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from estimation.factors.residuals import (
    contact_step_factor,
    geometric_consistency_factor,
    non_penetration_factor,
)
from estimation.geometry.metrics import surface_points, symmetry_group
from estimation.geometry.sdf import ExactSignedDistance, SdfConfig, signed_distance_field
from estimation.geometry.se3 import transform_points
from estimation.interface import Estimate, Estimator, Observation, Particle, Scene
from estimation.tacgraph.particles import ParticleConfig, close_up_to_symmetry, initial_particles
from estimation.validate import check_rigid_transform

REST = gtsam.symbol("o", 0)
# Priors that hold iSAM2 at a Levenberg-Marquardt answer (see _ParticleGraph.redo_step).
_PIN_POSE = gtsam.noiseModel.Isotropic.Sigma(6, 1e-7)
_PIN_POINT = gtsam.noiseModel.Isotropic.Sigma(3, 1e-7)


def _contact_key(t: int) -> int:
    return gtsam.symbol("c", t)


def _force_key(t: int) -> int:
    return gtsam.symbol("f", t)


def _subset(values: gtsam.Values, keys) -> gtsam.Values:
    """The entries of ``values`` at ``keys`` (o_r a Pose3, the rest Point3)."""
    subset = gtsam.Values()
    for key in keys:
        if key == REST:
            subset.insert(key, values.atPose3(key))
        else:
            subset.insert(key, values.atPoint3(key))
    return subset


def penetration_samples(
    mesh, area_count: int, max_vertices: int, seed: int = 0
) -> tuple[np.ndarray, int]:
    """h2's object samples: ``area_count`` points spread by area, then the mesh's vertices.

    Args:
        mesh: The object's watertight surface, object frame, m.
        area_count: Points spread uniformly by area (``surface_points``).
        max_vertices: The most vertices taken; a mesh with more gives a random subset drawn
            with ``seed`` (0: none).
        seed: Seed of both samplers (private generators: the global RNG is untouched).

    Returns:
        (N, 3) m, object frame: the area samples first, then the vertices; and the number
        of area samples (the first rows).
    """
    if isinstance(max_vertices, bool) or not isinstance(max_vertices, int) or max_vertices < 0:
        raise ValueError(f"max_vertices must be an integer >= 0, got {max_vertices!r}")
    area = surface_points(mesh, area_count, seed)
    vertices = np.asarray(mesh.vertices, dtype=float)
    if len(vertices) > max_vertices:
        chosen = np.random.default_rng(seed).choice(len(vertices), max_vertices, replace=False)
        vertices = vertices[np.sort(chosen)]
    return np.concatenate([area, vertices]), len(area)


@dataclass(frozen=True)
class RelinearizeThreshold:
    """iSAM2 relinearises a variable once its estimate moves further than this from its
    linearisation point. The factors are smooth at these scales (the error of a stale
    linearisation is second order: ~0.01 mm here), and past them every factor on o_r would be
    relinearised at every step, making an update O(T).

    Attributes:
        rest: (rad, m) for o_r's rotation and translation components.
        contact_m: For c_t.
        force_n: For f_t.
    """

    rest: tuple[float, float] = (0.005, 5e-4)
    contact_m: float = 1e-3
    force_n: float = 0.2


@dataclass(frozen=True)
class TacGraphConfig:
    """TacGraph's settings. Sigmas are the factors' noise models (paper's Σ_i), SI units.

    Attributes:
        particles: K, the number of rest-pose particles.
        oversample: t = 0 draws ``oversample`` × K particles (K₀); the first contact step
            updates them all and keeps the K with the lowest H (see the module docstring).
            Measured, oracle inputs, 20 episodes per object, Gauss-Newton: with 1 (the
            paper's K), final ADD 2.51 and 6.23 mm on the two rectangles (the slanted one's
            failures half-turned twins, 28 mm off); with 3, 2.02 and 2.46 mm, none over
            10 mm, and 0.43-0.72 mm on the other four. The first contact's update costs
            about 3× a later one.
        tie_ratio: Past K₀, t = 0 also keeps the distinct candidates whose ICP cost is within
            this factor of the best one's, up to ``max_oversample`` × K in all (None: K₀
            exactly). Where a flat face covers the whole pad, the cloud leaves the rotation
            about the closing axis and the position along the face open, and on the
            slanted rectangle 84 of its 96 candidates fit within 2× of the best: choosing
            48 of them by cost was choosing by noise, and dropped the true basin (episode
            0: the candidate 2.6 mm from the truth ranked 53rd; final ADD 5.6 mm, 1.6 with
            it kept). On the curved objects few candidates tie (3-84 of 768), so their K₀
            rarely grows. Measured, oracle inputs, 10 episodes: slanted rectangle 2.26 →
            1.94 mm, the others unchanged; 20 episodes: 2.25 → 2.03 mm.
        cull_tie_margin: The first contact step also keeps, past the K, the particles whose
            H is within this of the K-th lowest (up to ``max_oversample`` × K), and the next
            contact step, which updates them all as the first did, keeps K of them (None: K
            at the first contact). One poke often tells the candidates apart by noise only:
            in the rectangle's seed 57 the 73 particles' H after it ran from 0.40 to 1.9,
            the K = 16 kept were all 4.1 mm or more off and the episode ended 5.2 mm off;
            the nearest (2.0 mm) was 24th, at H 0.87. The estimator ``tacgraph-ties`` sets
            0.5; off by default, as the second contact then costs about as much as the
            first (the median update of the evaluation's episodes: 42 -> 96 ms, two
            workers). Measured, ``tacgraph-ties`` against ``tacgraph``, 100 oracle
            episodes per object (seeds 0-99): final ADD rectangle 0.61 -> 0.56 mm (seed 57
            5.17 -> 0.29, seed 4 3.14 -> 0.61), its contact error 2.81 -> 2.67 mm; slanted
            rectangle 1.82 -> 1.55 mm (still two half-turned twins, seeds 13 and 44, of
            the two estimators' own particle draws); wrench 0.32 -> 0.37; the others
            within 0.01 mm; contact error over all six 2.06 -> 2.10 mm (the curved
            objects' 0.1 mm worse); insertions 384 -> 383 of 400. Under ``tacgraph``'s
            generator (the same particles) 0.5 gave slanted 1.32 and rectangle 0.63 mm,
            0.25 gave 1.43 and 0.63 mm.
        max_oversample: The most particles ``tie_ratio`` keeps, as a multiple of K. The
            first contact step's update grows with them (the slanted rectangle's, from 86
            to about 155 ms with 84).
        particle: The heuristic's grid: twice the paper-like default's rotations and 50 %
            more offsets (96 candidates on a rectangle, from 32), as K₀ needs more
            distinct candidates than 32 (K₀ = 48 from the default grid: 4.05 mm).
        point_sigma_m: h1, per observed point (sensor noise plus model error).
        point_huber_k: h1's Huber threshold in sigmas (0 for plain least squares): camera
            clouds carry flying pixels at silhouettes, which a quadratic loss lets pull.
        penetration_sigma_m: h2, per penetrating object sample.
        contact_sigma_m: h3, both rows.
        force_sigma_n, torque_sigma_nm: h4 rows: twice the tactile wrench's noise per axis
            as it was (the first learned models': 0.29 N, 6.4 N·mm), for the contact model's
            own error. Measured on four objects, 10 episodes each: total final ADD 13.6 mm
            with sigmas equal to the noise, 9.2 mm with twice, 10.4 mm with three times.
            Twice today's noise (0.3 N, 7.2 N·mm) lowered the contact error but lost
            insertions (info-gain 73/80 against 77/80, 20 episodes; README).
        rest_prior_sigma: Weak prior on o_r about its initial value: (rad, m).
        contact_prior_sigma_m: Weak prior on c_t about its initial guess.
        force_prior_sigma_n: Weak prior on f_t about the measured force.
        max_points: h1 uses a random subset of this many observed points.
        object_samples: Object surface samples for h2, spread by area (and the contact
            guess's candidates).
        vertex_samples: h2 also takes the mesh's vertices, at most this many (a seeded
            random subset of a mesh with more; 0: area samples only). The deepest point of
            a polyhedral surface in any direction is one of its vertices, so with them h2
            sees every corner and rim: 400 area samples lie about 4 mm apart, and at the
            contact steps of ten oracle episodes the estimate's deepest vertex was 0.18-0.26
            mm inside the environment on average (cylinder, rectangle, wrench; at worst
            1.8 mm), 0.015-0.05 mm with the vertices. The contact guess keeps to the area
            samples: with the vertices in it too, the rectangles' contact error was worse
            (20 oracle episodes, rectangle 3.32 against 2.92 mm). Measured
            with ``redo_rise`` 3, oracle inputs, 40 episodes per object (seeds 0-39), final
            ADD / contact error from 0.39 / 2.62 (cylinder), 0.49 / 2.20 (quarter
            cylinder), 0.97 / 2.68 (rectangle), 1.50 / 2.78 (slanted rectangle), 0.81 /
            1.88 (wrench), 0.55 / 1.77 mm (screwdriver) to 0.25 / 2.05, 0.32 / 1.95, 0.58 /
            2.74, 1.31 / 2.22, 0.35 / 1.72, 0.33 / 1.42 mm; scripted insertions 209 → 228
            of 240. ``redo_rise`` 3 alone moved no final ADD by more than 0.08 mm.
        penetration_margin_m: h2 keeps the samples within this distance of the environment at
            the step's initial estimate (the others cannot touch it).
        isam_iterations: Extra iSAM2 relinearise-and-solve passes per step.
        step_control: Guard every contact step's Gauss-Newton result: when it leaves the
            particle's H above what it was at the previous estimate (with the new contact and
            force at their guesses), the step is redone from there by Levenberg-Marquardt on
            the particle's graph, and iSAM2 is pinned to LM's answer until the next step (see
            ``_ParticleGraph.redo_step``). On by default; the estimator ``tacgraph-gn`` has
            it off (the paper's plain iSAM2).
        lm_iterations: Most LM iterations of such a redone step.
        redo_rise: A contact step is also redone by LM, from the Gauss-Newton result,
            when that result's H exceeds the previous H by more than this (None: only
            overshoots are redone). One or two Gauss-Newton steps often stop short at a new
            contact (the hinge of h2 and the SDFs of h3 are far from linear there): in the
            slanted rectangle's episode 13, a particle 2.8 mm from the truth was left at
            H = 4.5 after the second poke, 0.7 once converged, below the half-turned twin
            that then won (1.4). A converged contact step adds about half a χ² of its ~10
            rows to H, so a rise of a few is a step that stopped short. Measured with the
            holding of overshoots past ``redo_max_particles`` (``_ParticleGraph.hold``),
            20 episodes each, area samples only: oracle, a limit of 10 took the slanted
            rectangle from 2.03 to 1.46 mm (its contact error 3.32 → 2.70 mm), the other
            five within 0.06 mm; learned, info-gain's insertions 77/80 as before. The
            vertices of ``vertex_samples`` make h2's hinge denser and more steps stop
            short: with them and a limit of 10, one slanted-rectangle episode in ten
            ended in the half-turned twin (27.5 mm; a particle 0.9 mm off was left at
            H = 1.97 and converges to 0.94, below the twin's 1.33), 3.90 mm on average;
            with 3, 1.48 mm, and info-gain inserted 156/160 on learned inputs (seeds 0-39;
            152/160 with 10 and no vertices). The bench update at K = 16, T = 3: 17.6 ms.
        redo_cost_margin: The redos run in order of the particles' H before the step, and a
            particle whose H before the step already exceeds the best H after it (of the
            particles done so far) by more than this is not redone: H only grows with
            the new factors, so from there it ends with a weight below exp(-margin)
            whatever LM does (see ``TacGraph._redo_steps``). None redoes every one. With
            5 (weight < 0.7 %), the bench update at K = 16 took about a third of the
            time of redoing all, with the same accuracy on the six objects.
        redo_max_particles: Once the particles are culled to K (see ``oversample``), at most
            this many redos per step, in the same order (None: no limit). The estimate is
            the lowest H, and guarding the particles behind it changed nothing measurable
            (20 oracle episodes on the rectangles and the wrench: final ADD within 0.03 mm
            of redoing all, with 1, 2 or 4), at about 5 ms a redo. The first contact step,
            which decides which particles survive, redoes every one within the margin.
        contender_redos: Past ``redo_max_particles``, at most this many more redos a step,
            each only for a particle whose H before the step is below the best H after it
            so far: H only grows with a step's factors, so only such a particle can still
            become the estimate, and a Gauss-Newton step that stopped short would drop it
            (in the slanted rectangle's episode 98, a particle left at H = 8.5 converges
            to 1.0, 0.5 mm from the truth, below the half-turned twin's 1.2 that won).
            Measured with oracle inputs, 100 episodes per object (seeds 0-99): the
            slanted rectangle's final ADD 2.48 → 1.66 mm, the rectangle's 0.86 → 0.78 mm
            (contact 2.96 → 2.84 mm), the other four within 0.01 mm; scripted insertions
            551 → 562 of 600; on seeds 100-199 the slanted rectangle 2.50 → 2.39 mm, the
            others within 0.06 mm. The bench update at K = 16, T = 3: about 16 → 17 ms
            (a second plain redo, without the condition, took it to 20-21 ms).
        relinearize: iSAM2's relinearisation thresholds per variable type.
        retire_cost_margin: A particle whose H exceeds the best one's by more than this is
            no longer updated (None keeps all). Such particles cost as much as the others,
            and their weight is below exp(-margin). A margin of 10⁴ took the bench update
            from 20 to 14 ms with the same final ADD on every object; 92 had hurt accuracy
            then, when the particles were the K drawn at t = 0. With ``oversample`` the K
            kept are the best at the first contact, and 100 left every object's final ADD
            within noise (20 oracle episodes per object) and cut the update by a quarter.
        duplicate_m: A particle closer than this to one with a lower H (translation plus
            the rotation angle times 20 mm) is no longer updated (None keeps duplicates).
            Particles that start in one basin end at one pose: on the bench's rectangle
            the 16 were two clusters within 0.4 mm after a few pokes, each costing a full
            update. Retiring them left every final ADD within 0.04 mm (20 oracle
            episodes per object) and took the later updates from about 20 to 5-12 ms.
        duplicates_up_to_symmetry: Measure that distance up to the object's proper
            symmetries (``estimation.geometry.metrics.symmetry_group``, as the ADD is): a rest
            pose turned by one of them puts the same surface in the same place, the same
            hypothesis but for h2's samples and the SDF grid, which are not symmetric.
            Off by default: it is faster but less accurate. The cylinder's 16 particles
            after its first contact are about 3 poses up to its 256 symmetries, and
            retiring the copies took two 12-poke episodes' updates from 658 and 479 ms to
            326 and 308 ms (2026-12-18, one core); but the copies are not redundant: 100
            oracle episodes per object (seeds 0-99), final ADD rectangle 0.61 -> 0.68 mm
            (8 episodes worse by more than 0.2 mm, 1 better; insertions 88 -> 84 of 100),
            wrench 0.32 -> 0.34 (10 worse, 3 better), screwdriver 0.29 -> 0.31 (5 worse,
            2 better), cylinder 0.26 either way.
        marginalize_lag: Keep this many steps nonlinear and fold older ones into a Gaussian
            factor on o_r (flat update time in T; see ``_ParticleGraph._fold_oldest``);
            0 keeps every step nonlinear.
        object_sdf: Grid settings of the object's SDF.
        environment_sdf: Grid settings of the environment's SDF in the factors, or None
            (the default) for the exact distance: a plate-and-step environment has few
            faces, so exact is as fast as a grid here and does not round the SDF within a
            voxel of its edges (measured: a 1 mm grid made the final ADD worse, 1.9 mm
            against 0.55 mm).
        environment_broad_phase_voxel_m: Voxel of a coarse environment grid that only picks
            h2's samples and the contact guess at each step (a voxel's rounding at edges is
            far inside ``penetration_margin_m``). The exact distance of all 400 samples cost
            a quarter of an update; the grid, a few microseconds.
    """

    particles: int = 16
    oversample: int = 3
    tie_ratio: float | None = 2.0
    max_oversample: int = 6
    cull_tie_margin: float | None = None
    point_sigma_m: float = 1e-3
    point_huber_k: float = 1.345
    penetration_sigma_m: float = 5e-4
    contact_sigma_m: float = 1e-3
    force_sigma_n: float = 0.6
    torque_sigma_nm: float = 0.012
    rest_prior_sigma: tuple[float, float] = (1.0, 0.05)
    contact_prior_sigma_m: float = 0.02
    force_prior_sigma_n: float = 2.0
    max_points: int = 300
    object_samples: int = 400
    vertex_samples: int = 500
    penetration_margin_m: float = 0.01
    isam_iterations: int = 1
    step_control: bool = True
    lm_iterations: int = 20
    redo_rise: float | None = 3.0
    redo_cost_margin: float | None = 5.0
    redo_max_particles: int | None = 1
    contender_redos: int = 1
    relinearize: RelinearizeThreshold = field(default_factory=lambda: RelinearizeThreshold())
    retire_cost_margin: float | None = 100.0
    duplicate_m: float | None = 5e-4
    duplicates_up_to_symmetry: bool = False
    marginalize_lag: int = 4
    object_sdf: SdfConfig = field(default_factory=lambda: SdfConfig(voxel_m=5e-4))
    environment_sdf: SdfConfig | None = None
    environment_broad_phase_voxel_m: float = 2e-3
    particle: ParticleConfig = field(
        default_factory=lambda: ParticleConfig(
            rotations=16, offsets=3, icp_bounded=True, icp_prune_after=4
        )
    )

    def __post_init__(self):
        for name in ("particles", "oversample"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if self.tie_ratio is not None and not self.tie_ratio >= 1.0:
            raise ValueError(f"tie_ratio must be >= 1 or None, got {self.tie_ratio}")
        if (
            isinstance(self.max_oversample, bool)
            or not isinstance(self.max_oversample, int)
            or self.max_oversample < self.oversample
        ):
            raise ValueError(
                f"max_oversample must be an integer >= oversample ({self.oversample}), "
                f"got {self.max_oversample!r}"
            )
        if self.step_control and self.lm_iterations < 1:
            raise ValueError(
                f"step_control needs lm_iterations >= 1, got {self.lm_iterations}; "
                "or set step_control=False"
            )
        if self.redo_max_particles is not None and (
            isinstance(self.redo_max_particles, bool)
            or not isinstance(self.redo_max_particles, int)
            or self.redo_max_particles < 1
        ):
            raise ValueError(
                "redo_max_particles must be an integer >= 1 or None, "
                f"got {self.redo_max_particles!r}"
            )
        if (
            isinstance(self.contender_redos, bool)
            or not isinstance(self.contender_redos, int)
            or self.contender_redos < 0
        ):
            raise ValueError(
                f"contender_redos must be an integer >= 0, got {self.contender_redos!r}"
            )
        if (
            isinstance(self.vertex_samples, bool)
            or not isinstance(self.vertex_samples, int)
            or self.vertex_samples < 0
        ):
            raise ValueError(f"vertex_samples must be an integer >= 0, got {self.vertex_samples!r}")
        if self.duplicate_m is not None and not self.duplicate_m >= 0.0:
            raise ValueError(f"duplicate_m must be >= 0 or None, got {self.duplicate_m}")
        if self.redo_rise is not None and not self.redo_rise >= 0.0:
            raise ValueError(f"redo_rise must be >= 0 or None, got {self.redo_rise}")
        if self.cull_tie_margin is not None and not self.cull_tie_margin >= 0.0:
            raise ValueError(f"cull_tie_margin must be >= 0 or None, got {self.cull_tie_margin}")
        if self.redo_cost_margin is not None and not self.redo_cost_margin >= 0.0:
            raise ValueError(f"redo_cost_margin must be >= 0 or None, got {self.redo_cost_margin}")


class _ParticleGraph:
    """One particle: its own iSAM2 and a copy of its factors for scoring."""

    def __init__(self, rest_T: np.ndarray, threshold: RelinearizeThreshold, lm_iterations: int = 0):
        params = gtsam.ISAM2Params()
        params.setOptimizationParams(gtsam.ISAM2GaussNewtonParams())
        thresholds = gtsam.ISAM2ThresholdMap()
        rotation_rad, translation_m = threshold.rest
        thresholds.insert(("o", np.array([rotation_rad] * 3 + [translation_m] * 3)))
        thresholds.insert(("c", np.full(3, threshold.contact_m)))
        thresholds.insert(("f", np.full(3, threshold.force_n)))
        params.setRelinearizeThreshold(thresholds)
        params.relinearizeSkip = 1
        self.isam = gtsam.ISAM2(params)
        self.rest_T = rest_T
        self.values = None
        self.cost = np.inf
        self.alive = True
        self.rest_threshold = np.repeat(threshold.rest, 3)
        self.scored_rest = None
        self.fixed: list = []  # the t = 0 factors, nonlinear for good
        self.steps: list = []  # per kept nonlinear step: [(iSAM2 factor index, factor)]
        self.folded = None  # (iSAM2 index, LinearContainerFactor) of the folded steps
        # The folded steps' priors on their c and f, left in iSAM2 (see _fold_oldest): no
        # other factor touches those variables any more.
        self.folded_priors: list = []
        self.pins: list[int] = []  # iSAM2 indices of the priors that hold an LM answer
        self.lm_params = None
        if lm_iterations:
            # Marquardt's diagonal damping: the variables are in m, rad and N with mm-level
            # sigmas, so a damping of lambda * I would need lambda ~ 1e8 to bite (GTSAM's
            # default upper bound is 1e5, and LM stalled at its start).
            self.lm_params = gtsam.LevenbergMarquardtParams()
            self.lm_params.setMaxIterations(lm_iterations)
            self.lm_params.setDiagonalDamping(True)
            self.lm_params.setlambdaUpperBound(1e12)
            # Back in the basin is enough (the next steps refine it): stop at a 1 % gain.
            self.lm_params.setRelativeErrorTol(1e-2)

    def add(
        self,
        factors: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        iterations: int,
        marginalize_lag: int = 0,
        foldable: bool = True,
        rise_limit: float | None = None,
    ):
        """Adds one step's factors; with ``marginalize_lag`` > 0, first folds the oldest
        step's nonlinear factors into a Gaussian factor on o_r once that many steps are kept
        (see :meth:`_fold_oldest`). ``foldable=False`` (the t = 0 factors: h1 and the rest
        prior) keeps these factors nonlinear for good.

        Returns:
            With step control, when the Gauss-Newton result needs redoing (see
            :meth:`redo_step`): (H before the step, the values to redo it from, H there).
            Those are the previous estimate with the new variables at their guesses where
            the result's H is above theirs (the step overshot), and the result itself where
            its H rose by more than ``rise_limit`` over the previous H (it may not have
            converged). Else None.
        """
        previous, previous_cost = self.values, self.cost
        try:
            removed = []
            if marginalize_lag and len(self.steps) >= marginalize_lag:
                factors, removed = self._fold_oldest(factors)
            removed, self.pins = removed + self.pins, []
            result = self.isam.update(factors, values, removed)
            indices = list(result.getNewFactorsIndices())
            if self.folded is not None and self.folded[0] is None:
                self.folded = (indices[-1], self.folded[1])  # the merged factor went last
            for _ in range(iterations):
                self.isam.update()
            self.values = self.isam.calculateEstimate()
        except RuntimeError:  # indeterminant system, or a solver failure: this particle is out
            self.alive, self.cost = False, np.inf
            return None
        if not foldable:
            self.fixed += [factors.at(i) for i in range(factors.size())]
        else:  # this step's nonlinear factors, for the fold that will take them
            self.steps.append(
                [
                    (index, factors.at(i))
                    for i, index in enumerate(indices)
                    if not isinstance(factors.at(i), gtsam.LinearContainerFactor)
                ]
            )
        self.rest_T = self.values.atPose3(REST).matrix()
        self.cost = self._cost(factors)
        self.alive = bool(np.isfinite(self.cost) and np.all(np.isfinite(self.rest_T)))
        if self.lm_params is not None and previous is not None and values.size() and self.alive:
            # H had the step stayed put: H before it plus the new factors at the previous
            # estimate and the new variables' guesses (the folded Gaussian stands for factors
            # already counted in H, so it is left out).
            start = gtsam.Values(previous)
            start.insert(values)
            added = sum(
                factors.at(i).error(start)
                for i in range(factors.size())
                if not isinstance(factors.at(i), gtsam.LinearContainerFactor)
            )
            if self.cost > previous_cost + added:  # overshot: from where it stood
                return previous_cost, start, previous_cost + added
            if rise_limit is not None and self.cost > previous_cost + rise_limit:
                return previous_cost, gtsam.Values(self.values), self.cost  # from here
        return None

    def redo_step(self, start: gtsam.Values) -> None:
        """Redoes a contact step by Levenberg-Marquardt from ``start``: the previous
        estimate with the new variables at their guesses where the Gauss-Newton result
        raised H above theirs, or that result where it may have stopped short
        (``TacGraphConfig.redo_rise``).

        iSAM2 has no step control, and a new contact can make its undamped step overshoot
        along the directions the touch leaves open: started at the true rest pose, one
        slanted-rectangle step went 11.7 mm off with H from 1.1 to 713. When that happens
        (H above its value had the step stayed at the previous estimate, the new contact and
        force at their guesses), Levenberg-Marquardt solves the same graph from there, and
        tight priors on every variable hold iSAM2 at LM's answer until the next step removes
        them (a GN step from that answer, taken at once, overshot again).

        LM solves the window (:meth:`window`): the folded steps' contact points and forces
        have nothing but their priors left, so they cannot move o_r, and solving them too
        made each redo grow with T (on the bench's rectangle, 1.5 ms an LM iteration at
        step 2, 5 ms at step 8).
        """
        graph, keys = self.window()
        window_start = _subset(start, keys)
        try:
            optimizer = gtsam.LevenbergMarquardtOptimizer(graph, window_start, self.lm_params)
            optimum = optimizer.optimize()
            cost = optimizer.error()  # H of the window at LM's answer, as LM last evaluated it
        except RuntimeError:  # LM failed: keep the Gauss-Newton result
            return
        outside = sum(prior.error(self.values) for prior in self.folded_priors)
        self.hold(optimum, float(cost + outside), keys)

    def window(self) -> tuple[gtsam.NonlinearFactorGraph, list[int]]:
        """The factors that still bear on o_r and their variables: the t = 0 factors, the
        kept steps' factors and the folded steps' Gaussian. The rest of iSAM2's graph is
        the folded steps' priors on their own c and f (and removed, empty slots).
        """
        graph = gtsam.NonlinearFactorGraph()
        for factor in self.fixed:
            graph.add(factor)
        for step in self.steps:
            for _, factor in step:
                graph.add(factor)
        if self.folded is not None:
            graph.add(self.folded[1])
        return graph, graph.keyVector()

    def hold(self, values: gtsam.Values, cost: float, keys: list[int] | None = None) -> None:
        """Moves the particle to ``values``, whose H is ``cost``, if that is below its H:
        tight priors on every variable of the window (:meth:`window`) hold iSAM2 there until
        the next step removes them. With the previous estimate (and the new variables'
        guesses) as ``values``, this rejects an overshooting Gauss-Newton step, as LM
        rejects a step that raises its cost, without LM's iterations. ``keys``: the
        window's, where the caller has them.
        """
        if not cost < self.cost:
            return
        try:
            pins = gtsam.NonlinearFactorGraph()
            for key in keys if keys is not None else self.window()[1]:
                if key == REST:
                    pins.add(gtsam.PriorFactorPose3(key, values.atPose3(key), _PIN_POSE))
                else:
                    pins.add(gtsam.PriorFactorPoint3(key, values.atPoint3(key), _PIN_POINT))
            self.pins = list(self.isam.update(pins, gtsam.Values()).getNewFactorsIndices())
            self.values = self.isam.calculateEstimate()
        except RuntimeError:  # the pinned solve failed: keep the Gauss-Newton result
            return
        self.rest_T = self.values.atPose3(REST).matrix()
        self.cost = float(cost)
        self.scored_rest = None
        self.alive = bool(np.isfinite(self.cost) and np.all(np.isfinite(self.rest_T)))

    def _fold_oldest(self, factors: gtsam.NonlinearFactorGraph):
        """Marginalises the oldest kept step's contact point and force out of its factors at
        the current estimate, leaving a Gaussian factor on o_r alone (a fixed-lag smoother).
        Every factor touches o_r, so without this each relinearisation of o_r would
        relinearise every past step: O(T) per update instead of O(1). That step's weak priors
        on c and f stay, so those variables remain determined. The first steps (and the t = 0
        geometry, h1) stay nonlinear: folding while the estimate still moves would freeze a
        poor linearisation.

        Returns:
            The new factors with the folded ones appended, and the iSAM2 indices to remove.
        """
        estimate = self.isam.calculateEstimate()
        old = gtsam.NonlinearFactorGraph()
        removed, eliminate = [], []
        oldest = self.steps.pop(0)
        for index, factor in oldest:
            if isinstance(factor, gtsam.PriorFactorPoint3):
                self.folded_priors.append(factor)  # kept: see the docstring
                continue
            old.add(factor)
            removed.append(index)
            eliminate += [key for key in factor.keys() if key != REST and key not in eliminate]
        if old.size() == 0:
            return factors, []
        linear = old.linearize(estimate)
        if eliminate:
            _, linear = linear.eliminatePartialMultifrontal(gtsam.Ordering(eliminate))
        if self.folded is not None:
            # One Gaussian factor for all folded steps, not one more per step (which made the
            # update grow 1.5x from T = 3 to 30): the previous one, moved to the current
            # estimate as iSAM2 relinearises it anyway, summed with the new one.
            index, previous = self.folded
            linear.push_back(previous.linearize(estimate))
            removed.append(index)
        merged = gtsam.LinearContainerFactor(gtsam.HessianFactor(linear), estimate)
        folded = gtsam.NonlinearFactorGraph(factors)
        folded.add(merged)
        self.folded = (None, merged)  # its iSAM2 index is set once it is added
        self.scored_rest = None  # the graph changed: score it afresh
        return folded, removed

    def _cost(self, new_factors) -> float:
        """H at the current estimate. Re-evaluating every factor is O(T); like iSAM2's own
        relinearisation, old factors are re-scored only once o_r has moved by more than the
        threshold since they were last scored, otherwise only the new factors are added.
        """
        rest = gtsam.Pose3(self.rest_T)
        moved = self.scored_rest is None or np.any(
            np.abs(self.scored_rest.localCoordinates(rest)) > self.rest_threshold
        )
        if moved:
            # iSAM2's own graph: the kept steps, the folded ones as Gaussian factors (removed
            # slots are empty and score nothing).
            self.scored_rest = rest
            cost = self.isam.getFactorsUnsafe().error(self.values)
        else:
            cost = self.cost + new_factors.error(self.values)
        return float(cost) if np.isfinite(cost) else np.inf


class TacGraph(Estimator):
    """The TacGraph estimator. See the module docstring."""

    name = "tacgraph"

    def __init__(self, config: TacGraphConfig = TacGraphConfig()):
        super().__init__()
        self.config = config

    # ------------------------------------------------------------------------- reset
    def reset(self, scene, observation, rng, initial_rest_poses: list | None = None) -> Estimate:
        """Starts an episode; ``initial_rest_poses`` adds known candidates to the particles."""
        self._extra = [
            check_rigid_transform("initial rest pose", p) for p in initial_rest_poses or []
        ]
        return super().reset(scene, observation, rng)

    def _reset(self, scene: Scene, observation: Observation, rng: np.random.Generator) -> Estimate:
        cfg = self.config
        start = time.perf_counter()
        self._environment_sdf = (
            signed_distance_field(scene.environment_mesh, cfg.environment_sdf)
            if cfg.environment_sdf is not None
            else ExactSignedDistance(scene.environment_mesh)
        )
        # Padded past the margin: a sample off this grid is further than the margin from the
        # environment's bounding box, so from the environment.
        voxel_m = cfg.environment_broad_phase_voxel_m
        self._environment_broad_phase = signed_distance_field(
            scene.environment_mesh,
            SdfConfig(voxel_m=voxel_m, padding_m=cfg.penetration_margin_m + 2 * voxel_m),
        )
        self._symmetries = (
            np.stack(symmetry_group(scene.object_mesh))
            if cfg.duplicates_up_to_symmetry
            else np.eye(4)[None]
        )
        self._object_samples, self._area_count = penetration_samples(
            scene.object_mesh, cfg.object_samples, cfg.vertex_samples
        )
        self._contact_prior_noise = gtsam.noiseModel.Isotropic.Sigma(3, cfg.contact_prior_sigma_m)
        self._force_prior_noise = gtsam.noiseModel.Isotropic.Sigma(3, cfg.force_prior_sigma_n)
        self._t = 0
        self._object_sdf, self._points, seeds = initial_particles(
            scene, observation, rng, cfg.particles * cfg.oversample, cfg.max_points,
            cfg.object_sdf, cfg.particle, self._extra,
            cfg.tie_ratio, cfg.particles * cfg.max_oversample,
        )  # fmt: skip
        # The paper's K, with no tied candidates past it: nothing to cull at the first contact.
        self._culled = cfg.oversample == 1 and len(seeds) <= cfg.particles
        self._culled_once = self._culled
        points = self._points
        self._particles = []
        for rest_T, _ in seeds:
            particle = _ParticleGraph(
                rest_T, cfg.relinearize, cfg.lm_iterations if cfg.step_control else 0
            )
            factors = gtsam.NonlinearFactorGraph()
            rotation_sigma, translation_sigma = cfg.rest_prior_sigma
            prior_noise = gtsam.noiseModel.Diagonal.Sigmas(
                np.array([rotation_sigma] * 3 + [translation_sigma] * 3)
            )
            factors.add(gtsam.PriorFactorPose3(REST, gtsam.Pose3(rest_T), prior_noise))
            factors.add(
                geometric_consistency_factor(
                    REST, points, self._object_sdf, cfg.point_sigma_m, cfg.point_huber_k
                )
            )
            _, env_value, _ = self._environment_query(rest_T, observation)
            self._add_penetration(factors, observation, env_value, rest_T)
            values = gtsam.Values()
            values.insert(REST, gtsam.Pose3(rest_T))
            particle.add(factors, values, cfg.isam_iterations, foldable=False)
            self._particles.append(particle)
        self.init_ms = 1e3 * (time.perf_counter() - start)
        return self._estimate_from(observation)

    # ------------------------------------------------------------------------- update
    def _update(self, observation: Observation) -> Estimate:
        cfg = self.config
        self._t += 1
        t = self._t
        redos = []
        for particle in self._particles:
            if not particle.alive:
                continue
            factors = gtsam.NonlinearFactorGraph()
            values = gtsam.Values()
            world_p, env_value, env_gradient = self._environment_query(particle.rest_T, observation)
            if not observation.in_contact:
                self._add_penetration(factors, observation, env_value, particle.rest_T)
            else:
                contact0, force0 = self._contact_guess(
                    observation, world_p, env_value, env_gradient
                )
                values.insert(_contact_key(t), contact0)
                values.insert(_force_key(t), force0)
                factors.add(
                    gtsam.PriorFactorPoint3(_contact_key(t), contact0, self._contact_prior_noise)
                )
                factors.add(gtsam.PriorFactorPoint3(_force_key(t), force0, self._force_prior_noise))
                # h2, h3 and h4 as one factor (see contact_step_factor).
                factors.add(
                    contact_step_factor(
                        REST,
                        _contact_key(t),
                        _force_key(t),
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
            if factors.size() == 0:
                continue
            redo = particle.add(
                factors, values, cfg.isam_iterations, cfg.marginalize_lag, rise_limit=cfg.redo_rise
            )
            if redo is not None:
                redos.append((*redo, particle))
        self._redo_steps(redos)
        self._retire_hopeless()
        self._retire_duplicates()
        if observation.in_contact and not self._culled:
            self._keep_best(cfg.particles)
        return self._estimate_from(observation)

    def _keep_best(self, count: int) -> None:
        """At the first contact step: keeps the ``count`` particles with the lowest H (the
        K of ``TacGraphConfig.oversample``), dropped ones for good; with ``cull_tie_margin``,
        those tied with the K-th too, and K of them at the next contact step.
        """
        self._particles.sort(key=lambda p: p.cost if p.alive else np.inf)
        margin = self.config.cull_tie_margin
        keep = count
        if margin is not None and not self._culled_once and len(self._particles) > count:
            limit = self._particles[count - 1].cost + margin
            limit = limit if np.isfinite(limit) else -np.inf
            most = self.config.max_oversample * count
            while keep < min(most, len(self._particles)) and self._particles[keep].cost <= limit:
                keep += 1  # (an infinite limit keeps none: dead particles are +inf, last)
        del self._particles[keep:]
        self._culled_once = True
        self._culled = keep <= count

    def _redo_steps(self, redos: list) -> None:
        """Step control (``TacGraphConfig.step_control``): redoes the particles whose
        Gauss-Newton step needs it, given as (H before the step, start values, H there,
        particle); those past ``redo_max_particles`` are held at their start values where
        those have the lower H (see ``_ParticleGraph.hold``).

        Past that limit, ``contender_redos`` more for particles whose H before the step is
        below the best H after it so far. In order of H before the step, and only while
        that H is within ``redo_cost_margin`` of the best H after the step so far: the new
        factors add to H, so a particle already that far behind before the step ends at
        least that far behind however well LM does, and its weight is below exp(-margin).
        This skipped most of the redos (each a whole LM solve) where particles had diverged.
        """
        margin = self.config.redo_cost_margin
        most = self.config.redo_max_particles if self._culled else None
        contenders = self.config.contender_redos
        pending = {id(particle) for *_, particle in redos}
        best = min(
            (p.cost for p in self._particles if p.alive and id(p) not in pending),
            default=np.inf,
        )
        ordered = sorted(redos, key=lambda redo: redo[0])
        for rank, (previous_cost, start, start_cost, particle) in enumerate(ordered):
            if margin is not None and previous_cost > best + margin:
                break  # sorted: every later one is further behind
            if most is None or rank < most:
                particle.redo_step(start)
            elif contenders and previous_cost < best:  # it could still be the estimate
                particle.redo_step(start)
                contenders -= 1
            else:  # no LM to spare: at least not worse than staying put
                particle.hold(start, start_cost)
            best = min(best, particle.cost)

    def _retire_hopeless(self) -> None:
        """Stops updating particles whose H exceeds the best one's by the retirement margin
        (their weight is exp(-margin), zero in float64).
        """
        margin = self.config.retire_cost_margin
        costs = [p.cost for p in self._particles if p.alive]
        if margin is None or not costs:
            return
        for particle in self._particles:
            if particle.alive and particle.cost > min(costs) + margin:
                particle.alive = False

    def _retire_duplicates(self) -> None:
        """Stops updating a particle that has converged onto one with a lower H: closer than
        ``duplicate_m`` (translation plus the rotation angle times 20 mm, as the initial
        particles are told apart), up to the object's symmetries where
        ``duplicates_up_to_symmetry``. Such particles follow the same basin and add nothing
        but cost; the lower-H one stands for both.
        """
        limit_m = self.config.duplicate_m
        alive = sorted((p for p in self._particles if p.alive), key=lambda p: p.cost)
        if limit_m is None or len(alive) < 2:
            return
        close = close_up_to_symmetry(np.stack([p.rest_T for p in alive]), self._symmetries, limit_m)
        kept: list[int] = []
        for i, particle in enumerate(alive):
            if close[i, kept].any():
                particle.alive = False
            else:
                kept.append(i)

    # ------------------------------------------------------------------------- helpers
    def _environment_query(self, rest_T, observation: Observation):
        """The object samples in the world at this step, and their environment SDF values and
        gradients from the broad-phase grid (+inf off it: those samples are further than the
        margin from the environment): what h2's sample selection and the contact guess need.
        """
        world_T_object = observation.world_T_gripper @ observation.in_hand_T @ rest_T
        world_p = np.ascontiguousarray(transform_points(world_T_object, self._object_samples))
        return world_p, *self._environment_broad_phase.evaluate_on_grid(world_p)

    def _near_samples(self, env_value) -> np.ndarray:
        """h2's object samples at this step: those within the margin of the environment."""
        return self._object_samples[env_value < self.config.penetration_margin_m]

    def _add_penetration(self, factors, observation: Observation, env_value, rest_T) -> None:
        """h2 on the object samples that are near the environment at this step, with the
        particle's ``rest_T`` before it.
        """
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

    def _contact_guess(self, observation: Observation, world_p, value, gradient):
        """c_t: the area sample deepest into (or closest to) the environment, projected onto
        it; f_t: the measured force in the world frame.
        """
        area = self._area_count  # the vertices are left out (``vertex_samples``)
        world_p, value, gradient = world_p[:area], value[:area], gradient[:area]
        if not np.isfinite(value).any():  # contact reported, but no sample near: ask exactly
            value, gradient = self._environment_sdf.value_and_gradient(world_p)
        index = int(np.argmin(value))
        contact = world_p[index] - value[index] * gradient[index]
        force = observation.world_T_gripper[:3, :3] @ observation.grasp_wrench[:3]
        return contact, force

    def _estimate_from(self, observation: Observation) -> Estimate:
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
        if trusted and observation.in_contact and best.values.exists(_contact_key(self._t)):
            contact = np.asarray(best.values.atPoint3(_contact_key(self._t)), float)
            force = np.asarray(best.values.atPoint3(_force_key(self._t)), float)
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


class TacGraphGN(TacGraph):
    """TacGraph without step control (``TacGraphConfig.step_control=False``): every step is
    iSAM2's own Gauss-Newton step, as in the paper. Faster by the redos (about 5 ms an update
    at K = 16), less accurate where a new contact leaves directions open (the rectangles);
    see the README's "Step control" for the figures.
    """

    name = "tacgraph-gn"

    def __init__(self, config: TacGraphConfig = TacGraphConfig(step_control=False)):
        super().__init__(config)


class TacGraphTies(TacGraph):
    """TacGraph that keeps the particles tied with the K-th at the first contact and culls
    to K at the second (``TacGraphConfig.cull_tie_margin=0.5``): more accurate where the
    first poke does not tell the candidates apart (the rectangles), slower at the second
    contact, which updates them all as the first did.
    """

    name = "tacgraph-ties"

    def __init__(self, config: TacGraphConfig = TacGraphConfig(cull_tie_margin=0.5)):
        super().__init__(config)
