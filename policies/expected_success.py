"""``expected-success``: poke where the insertion is most likely to succeed afterwards.

Info-gain (:mod:`policies.info_gain`) pokes where the particles disagree most about what
they will feel, in metres of travel, contact point and lever arm alike; but the insertion
only cares whether the tip ends up within the clearance of the hole, and much of that
disagreement (how high the object sits in hand) does not matter to it. This policy scores
the candidates by the insertion itself.

Each particle k (weight w_k, above ``min_weight``) is taken in turn as the truth. Under a
candidate poke c, particle j would feel φ_cj and the truth feels φ_ck (info-gain's
prediction: travel, contact point, lever arm); the estimator's posterior after the poke is
modelled as

    p_c(j | k) ∝ w_j exp(−½ Σ_f ((φ_cjf − φ_ckf) / σ_f)²),

with σ the feel's noise (``travel_sigma_m`` for the travel, ``feel_sigma_m`` for the
others). Inserting from particle j succeeds for truth k when the tip's lateral error is
under ``lateral_tolerance_m`` and its vertical error under ``vertical_tolerance_m`` (up to
the object's symmetries about its insertion axis; the tip is the object's vertices within
``tip_height_m`` of its lowest). The score of c is the expected success

    E_c = Σ_k w_k Σ_j p_c(j | k) good(j, k),

and the policy makes the remaining candidate with the largest E_c, or inserts once the
estimate already succeeds with probability ``stop_probability`` under the particles (and
at least ``stop_min_particles`` carry weight), or after ``max_pokes``. Deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimation.config_checks import check_fields
from estimation.geometry.metrics import symmetry_group
from estimation.interface import Estimate, Observation, Scene
from policies.info_gain import InfoGainConfig, InfoGainPolicy
from tacgraph_gym.sim.poke_catalogue import CANONICAL_POKES
from tacgraph_gym.sim.pokes import Poke

__all__ = ["ExpectedSuccessConfig", "ExpectedSuccessPolicy", "tip_errors_m"]


@dataclass(frozen=True)
class ExpectedSuccessConfig:
    """The expected-success policy's settings. Lengths in m.

    Attributes:
        candidates: The pokes it chooses from, each at most once an episode (the discrete
            env's seven, which the hindsight reference chooses from too).
        travel_sigma_m: Noise of the predicted travel to the first touch.
        feel_sigma_m: Noise of the predicted contact point and lever arm.
        lateral_tolerance_m: Largest lateral tip error that still inserts (half the 3 mm
            clearance).
        vertical_tolerance_m: Largest vertical tip error that still inserts.
        tip_height_m: The tip: the object's vertices within this of its lowest.
        stop_probability: Insert once the estimate succeeds with this probability.
        stop_min_particles: ... with at least this many particles carrying weight.
        max_pokes: Insert after this many pokes.
        min_weight: Particles at or below this weight are left out.
    """

    candidates: tuple[Poke, ...] = tuple(named.poke for named in CANONICAL_POKES)
    travel_sigma_m: float = 5e-4
    feel_sigma_m: float = 2e-3
    lateral_tolerance_m: float = 1.5e-3
    vertical_tolerance_m: float = 2e-3
    tip_height_m: float = 4e-3
    stop_probability: float = 0.98
    stop_min_particles: int = 2
    max_pokes: int = 3
    min_weight: float = 1e-3

    def __post_init__(self) -> None:
        check_fields(
            self,
            positive=("travel_sigma_m", "feel_sigma_m", "lateral_tolerance_m",
                      "vertical_tolerance_m", "tip_height_m"),
            non_negative=("stop_min_particles", "max_pokes"),
            fractions=("stop_probability", "min_weight"),
        )  # fmt: skip
        if not self.candidates:
            raise ValueError("ExpectedSuccessConfig.candidates must not be empty")


def tip_errors_m(
    tip_points: np.ndarray, symmetries: list[np.ndarray], a_T: np.ndarray, b_T: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) lateral and vertical tip errors, m, of inserting from ``a_T`` if ``b_T`` is true.

    The insertion lines the *estimated* object frame up with the hole, so the true object ends
    up at ``inv(a) @ b`` in the hole's frame (the object frame of the estimate, z along the
    insertion axis). Lateral: the largest x-y distance of the tip points from where the hole
    wants them; vertical: the largest z distance; both at the symmetry about the insertion
    axis that gives the smallest lateral error.

    Args:
        tip_points: (V, 3) the tip's points, object frame.
        symmetries: (4, 4) object-frame symmetries about the insertion axis, identity first.
        a_T: (A, 4, 4) gripper_T_object_rest poses (the estimates).
        b_T: (B, 4, 4) likewise (the truths).
    """
    points = np.c_[tip_points, np.ones(len(tip_points))]
    relative = np.einsum("aij,bjk->abik", np.linalg.inv(a_T), b_T)  # (A, B, 4, 4)
    placed = np.einsum("abij,vj->abvi", relative, points)[..., :3]  # true tip, hole frame
    lateral = np.full((len(a_T), len(b_T)), np.inf)
    vertical = np.full_like(lateral, np.inf)
    for symmetry in symmetries:
        wanted = (points @ symmetry.T)[:, :3]  # (V, 3)
        gap = placed - wanted
        lat = np.linalg.norm(gap[..., :2], axis=-1).max(axis=-1)
        closer = lat < lateral
        lateral = np.where(closer, lat, lateral)
        vertical = np.where(closer, np.abs(gap[..., 2]).max(axis=-1), vertical)
    return lateral, vertical


class ExpectedSuccessPolicy:
    """Active touch scored by the insertion's expected success (module docstring).

    Args:
        config: The candidates, the noise model, the tolerances and the stopping rule.
    """

    name = "expected-success"

    def __init__(self, config: ExpectedSuccessConfig = ExpectedSuccessConfig()):
        self.config = config
        self._predictor = InfoGainPolicy(
            InfoGainConfig(candidates=config.candidates, min_weight=config.min_weight)
        )
        self._made: list[int] = []
        self._tips: np.ndarray | None = None
        self._symmetries: list[np.ndarray] = []
        sigma = [config.travel_sigma_m] + [config.feel_sigma_m] * 6
        self._sigma = np.array(sigma)

    def reset(self, scene: Scene, rng: np.random.Generator | None = None, budget: int = 3) -> None:
        """Starts an episode: the candidates' start poses, the object's tip and symmetries."""
        self._predictor.reset(scene)
        self._made = []
        vertices = np.asarray(scene.object_mesh.vertices)
        self._tips = vertices[vertices[:, 2] < vertices[:, 2].min() + self.config.tip_height_m]
        self._symmetries = [s for s in symmetry_group(scene.object_mesh) if s[2, 2] > 0.999]

    def observe(self, observation: Observation) -> None:
        """Unused: the particles carry what the score needs."""

    def scores(self, estimate: Estimate) -> tuple[np.ndarray, float]:
        """(C,) expected success of each candidate, and that of inserting now.

        Raises:
            RuntimeError: Before :meth:`reset`.
        """
        if self._tips is None:
            raise RuntimeError("ExpectedSuccessPolicy: scores() before reset(); call reset()")
        rest, weights = self._predictor.scored_particles(estimate)
        lateral, vertical = tip_errors_m(self._tips, self._symmetries, rest, rest)
        good = (lateral < self.config.lateral_tolerance_m) & (
            vertical < self.config.vertical_tolerance_m
        )  # good[j, k]: inserting from particle j succeeds if k is the truth
        now = float(weights @ good[0])  # the estimate is the best particle
        features = self._predictor.predict(rest).features()  # (C, K, 7)
        diff = (features[:, :, None] - features[:, None]) / self._sigma
        log_likelihood = -0.5 * np.sum(diff**2, axis=-1)  # (C, j, k)
        posterior = weights[None, :, None] * np.exp(
            log_likelihood - log_likelihood.max(axis=1, keepdims=True)
        )
        posterior /= posterior.sum(axis=1, keepdims=True)
        return np.einsum("k,cjk,jk->c", weights, posterior, good), now

    def next_poke(self, estimate: Estimate, pokes_done: int) -> Poke | None:
        """The candidate with the best expected success, or None to insert now."""
        config = self.config
        if pokes_done >= config.max_pokes or len(self._made) == len(config.candidates):
            return None
        expected, now = self.scores(estimate)
        carrying = sum(p.weight > config.min_weight for p in estimate.particles)
        if now >= config.stop_probability and carrying >= config.stop_min_particles:
            return None
        expected[self._made] = -np.inf
        best = int(np.argmax(expected))
        self._made.append(best)
        return config.candidates[best]
