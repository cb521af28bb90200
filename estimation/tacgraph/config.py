"""TacGraph's settings: the factors' noise models, the particles' schedule and the solver's."""

from __future__ import annotations

from dataclasses import dataclass, field

from estimation.config_checks import check_fields
from estimation.geometry.sdf import SdfConfig
from estimation.tacgraph.particles import ParticleConfig
from estimation.validate import check_int, check_number


@dataclass(frozen=True)
class RelinearizeThreshold:
    """How far a variable's estimate moves before iSAM2 relinearises its factors.

    The factors are smooth at these scales (a stale linearisation's error is second order,
    about 0.01 mm here); below them, every factor on o_r would be relinearised at every step,
    and an update would grow with T. The same thresholds decide when a particle's H is
    re-scored in full (``ParticleGraph``).

    Attributes:
        rest: (rad, m): o_r's rotation and translation components.
        contact_m: The contact points c_t.
        force_n: The contact forces f_t.
    """

    rest: tuple[float, float] = (0.005, 5e-4)
    contact_m: float = 1e-3
    force_n: float = 0.2

    def __post_init__(self) -> None:
        check_fields(self, positive=("rest", "contact_m", "force_n"))


def _tacgraph_particles() -> ParticleConfig:
    """The heuristic's grid for TacGraph: finer than the baselines', ICP bounded and pruned."""
    return ParticleConfig(rotations=16, offsets=3, icp_bounded=True, icp_prune=True)


@dataclass(frozen=True)
class TacGraphConfig:
    """TacGraph's settings. SI units; H is a particle's factor-graph cost (half a χ²).

    The sigmas are the factors' noise models (the paper's Σ_i). Why each default is what it
    is, with the measurements, is in ``docs/experiments.md``.

    Attributes:
        particles: K, the rest-pose particles kept once contact has told them apart.
        oversample: t = 0 draws K₀ = ``oversample`` × K particles, and the first contact step
            keeps the K with the lowest H: at t = 0 the touch leaves the rotation about the
            closing axis and the position along the fingers open, so the t = 0 fit cannot
            choose K of them.
        tie_ratio: Past K₀, t = 0 also keeps the distinct candidates whose ICP cost is within
            this factor of the best one's (≥ 1), up to ``max_oversample`` × K in all: where a
            flat face covers the pad, many candidates fit the cloud equally well and their
            order by cost is the noise's.
        max_oversample: The most particles t = 0 keeps, as a multiple of K (≥ ``oversample``).
        cull_ties: The first contact step also keeps, past the K, the particles whose H is
            within ``cull_tie_margin`` of the K-th lowest (up to ``max_oversample`` × K), and
            the next contact step keeps K of them. Off by default: the second contact then
            costs as much as the first; the estimator ``tacgraph-ties`` turns it on.
        cull_tie_margin: H margin of ``cull_ties``.
        point_sigma_m: h1, per observed point (sensor noise plus model error).
        point_huber_k: h1's Huber threshold in sigmas (0: plain least squares); camera clouds
            carry flying pixels at silhouettes, which a quadratic loss lets pull.
        penetration_sigma_m: h2, per penetrating object sample.
        contact_sigma_m: h3, both rows.
        force_sigma_n: h4's force rows, N: twice the tactile wrench's noise per axis, for the
            contact model's own error.
        torque_sigma_nm: h4's torque rows, N·m, likewise.
        rest_prior_sigma: Weak prior on o_r about its initial value: (rad, m).
        contact_prior_sigma_m: Weak prior on c_t about its initial guess.
        force_prior_sigma_n: Weak prior on f_t about the measured force.
        max_points: h1 uses a random subset of this many observed points.
        object_samples: Object surface samples spread by area, for h2 and the contact guess.
        vertex_samples: h2 also takes the mesh's vertices, at most this many (a seeded random
            subset of a mesh with more; 0: area samples only). The deepest point of a
            polyhedral surface in any direction is a vertex, so with them h2 sees every corner
            and rim, which the area samples (about 4 mm apart) miss. The contact guess keeps
            to the area samples.
        penetration_margin_m: h2 keeps the samples within this distance of the environment at
            the step's initial estimate (the others cannot touch it).
        isam_iterations: Extra iSAM2 relinearise-and-solve passes per step.
        step_control: Guard every contact step's Gauss-Newton result (``ParticleGraph``): a
            step that leaves H above staying put, or raises it by more than ``redo_rise``, is
            redone by Levenberg-Marquardt. Off, every step is iSAM2's own Gauss-Newton step,
            as in the paper (the estimator ``tacgraph-gn``).
        lm_iterations: Most LM iterations of a redone step (≥ 1 with ``step_control``).
        redo_rise: A contact step whose Gauss-Newton result raised H by more than this is
            redone from that result: a converged contact step adds about half a χ² of its ~10
            rows, so a rise of a few is a step that stopped short at a new contact.
        redo_cost_margin: Redos go in order of the particles' H before the step, and stop once
            that H is more than this above the best H after the step so far: the step only
            adds to H, so such a particle ends at least that far behind (weight below
            exp(-margin)) however well LM does.
        redo_max_particles: Once the particles are culled to K, at most this many redos a
            step, the lowest H before the step first; the others are held where they stood
            if that is lower (``ParticleGraph.hold``). While a cull is pending, the steps
            decide which particles survive, and every one within the margin is redone.
        contender_redos: Past ``redo_max_particles``, this many more redos a step for
            particles whose H before the step is below the best H after it so far: only
            those can still become the estimate.
        relinearize: iSAM2's relinearisation thresholds per variable type.
        retire_cost_margin: A particle whose H exceeds the best one's by more than this is no
            longer updated: it costs as much as the others, and its weight is below
            exp(-margin), zero in float64.
        duplicate_m: A particle closer than this to one with a lower H (translation plus the
            rotation angle times 20 mm) is no longer updated (0: none is): particles that
            start in one basin end at one pose, and the lower-H one stands for both.
        marginalize_lag: Steps kept nonlinear (≥ 1); older ones are folded into one Gaussian
            factor on o_r, so an update does not grow with T (``ParticleGraph``).
        object_sdf: Grid of the object's SDF (h1, h3, ICP). The environment's SDF in the
            factors is exact: a plate-and-step environment has few faces, and a grid would
            round it within a voxel of its edges.
        environment_broad_phase_voxel_m: Voxel of a coarse environment grid that only picks
            h2's samples and the contact guess at each step (its rounding at edges is far
            inside ``penetration_margin_m``; exact distances of every sample would cost a
            quarter of an update).
        particle: The heuristic's grid of initial rest poses: more rotations and offsets than
            the baselines' (96 candidates on a rectangle, from 32), as K₀ needs more distinct
            candidates.

    Raises:
        ValueError: For a count below its minimum or a margin, ratio or distance out of range.
    """

    particles: int = 16
    oversample: int = 3
    tie_ratio: float = 2.0
    max_oversample: int = 6
    cull_ties: bool = False
    cull_tie_margin: float = 0.5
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
    redo_rise: float = 3.0
    redo_cost_margin: float = 5.0
    redo_max_particles: int = 1
    contender_redos: int = 1
    relinearize: RelinearizeThreshold = field(default_factory=RelinearizeThreshold)
    retire_cost_margin: float = 100.0
    duplicate_m: float = 5e-4
    marginalize_lag: int = 4
    object_sdf: SdfConfig = field(default_factory=SdfConfig)
    environment_broad_phase_voxel_m: float = 2e-3
    particle: ParticleConfig = field(default_factory=_tacgraph_particles)

    def __post_init__(self):
        check_fields(
            self,
            positive=("point_sigma_m", "point_huber_k", "penetration_sigma_m", "contact_sigma_m",
                      "force_sigma_n", "torque_sigma_nm", "rest_prior_sigma",
                      "contact_prior_sigma_m", "force_prior_sigma_n", "max_points",
                      "object_samples", "penetration_margin_m", "isam_iterations",
                      "environment_broad_phase_voxel_m"),
        )  # fmt: skip
        check_int("particles", self.particles, 1)
        check_int("oversample", self.oversample, 1)
        check_int("max_oversample", self.max_oversample, self.oversample)
        check_number("tie_ratio", self.tie_ratio, 1.0)
        check_number("cull_tie_margin", self.cull_tie_margin, 0.0)
        check_int("vertex_samples", self.vertex_samples, 0)
        if self.step_control:
            check_int("lm_iterations", self.lm_iterations, 1)
        check_number("redo_rise", self.redo_rise, 0.0)
        check_number("redo_cost_margin", self.redo_cost_margin, 0.0)
        check_int("redo_max_particles", self.redo_max_particles, 1)
        check_int("contender_redos", self.contender_redos, 0)
        check_number("retire_cost_margin", self.retire_cost_margin, 0.0)
        check_number("duplicate_m", self.duplicate_m, 0.0)
        check_int("marginalize_lag", self.marginalize_lag, 1)
