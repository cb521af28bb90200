"""``info-gain``: active touch. Poke where the particles disagree most about what they will feel.

The paper's future work (section VII: actively select actions that drive down uncertainty),
made concrete with the estimator's own particles. For every candidate poke and every
rest-pose particle o_r^k the policy predicts, without simulating, what the poke would feel
if that particle were the truth; a poke whose outcome the particles agree on teaches the
estimator nothing, one they disagree on tells them apart. It makes the candidate they
disagree on most, and inserts once they agree on every candidate (or after ``max_pokes``).

**Prediction** (a poke is defined in gripper terms: :meth:`Poke.start_pose`). At the start
the object is in free space, so at rest in hand: ``world_T_object = start_pose @ o_r^k``.
It then translates along the poke direction d until it touches
(:func:`tacgraph_gym.sim.pokes.free_travel`, the vertex-ray computation :meth:`TactileWorld.poke`
uses, with points along the environment's sharp edges cast too), which gives per particle

- the travel s_k (m) to first touch,
- the contact point c_k (m, world): the first touch, averaged with the vertex hits that
  come within ``contact_tie_m`` of touching (the grasp gives under the poke's force),
- the lever arm l_k = τ_k / F = p_k × n_k (m): the torque about the gripper origin of a
  force F n_k at c_k, divided by F, where n_k is the environment's surface normal at the
  touch (the object face's, reversed, where an object face lands on an environment edge)
  in the gripper frame, and p_k = g_k⁻¹ c_k with g_k the start pose moved by s_k along d
  (the gripper at contact). The predicted wrench is w_k = F [n_k, l_k], F the poke's
  threshold.

A particle that would touch nothing within the poke's reach (``POKE_START_DISTANCE_M +
travel_limit_m``) feels no wrench: s_k is the reach, c_k the gripper origin at the end, l_k = 0.

**Score.** With φ_k = (s_k, c_k, l_k) ∈ R^7 (all in m) and weights w_k taken from the
particles whose weight exceeds ``min_weight``, renormalised to sum to 1, the disagreement of a
poke is the weighted standard deviation

    D = sqrt( Σ_k w_k ‖φ_k − φ̄‖² ),   φ̄ = Σ_k w_k φ_k,

in metres: the root of the squared spreads of travel, contact point and lever arm. It is 0
when all particles predict the same feel (identical poses, or poses related by a symmetry of
the object), whatever their weights.

**Decision.** Each candidate is made at most once an episode; the policy returns the
remaining candidate with the largest D (the first, on a tie: the paper's pokes come first),
or None (insert) when that D is below ``stop_disagreement_m`` with at least
``stop_min_particles`` particles in the score (a lone particle agrees with itself), or once
``max_pokes`` pokes have been made. Deterministic: no randomness, the same estimate gives
the same poke.

**Cost.** One batched ray cast over C candidates × K' particles (K' those above
``min_weight``), culled to the rays that can touch first; ``tacgraph bench`` times it
against the poke itself.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from estimation.interface import Estimate, Observation, Scene
from estimation.validate import check_int, check_number, check_positive
from tacgraph_gym.sim.poke_catalogue import CANDIDATE_POKES
from tacgraph_gym.sim.pokes import POKE_START_DISTANCE_M, Poke, free_travel

__all__ = [
    "InfoGainConfig",
    "InfoGainPolicy",
    "PokePrediction",
    "disagreement_m",
]


@dataclass(frozen=True)
class InfoGainConfig:
    """The info-gain policy's settings. Lengths in m.

    Attributes:
        candidates: The pokes it chooses from (each made at most once an episode); their
            targets must lie over the environment.
        stop_disagreement_m: Insert once the best remaining candidate's disagreement D is
            below this.
        stop_min_particles: ... but only if at least this many particles carry weight: when
            every other particle's weight has collapsed below ``min_weight``, a lone
            particle agrees with itself whatever the truth (TacGraph's weights often
            collapse onto a wrong particle after one poke), so that is no reason to stop.
        max_pokes: Insert after this many pokes (the paper makes 3).
        min_weight: Particles at or below this weight are left out of D (the others are
            renormalised).
        contact_tie_m: The predicted contact point is the mean of the vertex-ray hits within
            this much travel of the first, weighted down linearly with their extra travel
            (``free_travel``'s ``tie_m``): under the poke's force the grasp gives by about
            1.5 mm, so what the object then rests on is not the first vertex alone, and a
            face or an edge landing nearly flat must not make the point jump between its
            ends from one particle to the next.
        edge_spacing_m: Points this far apart along the environment's sharp convex edges
            (over 30 deg) are cast back onto the object with its vertices, so that an
            object face landing on an edge (the step's, say) is predicted where it touches
            and with that face's normal (vertex rays alone pass an edge by).
        edge_margin_m: Only the edge points within this distance (xy) of the candidates'
            targets' bounding box are cast.
    """

    candidates: tuple[Poke, ...] = CANDIDATE_POKES
    stop_disagreement_m: float = 5e-4
    stop_min_particles: int = 2
    max_pokes: int = 3
    min_weight: float = 1e-3
    contact_tie_m: float = 1e-3
    edge_spacing_m: float = 2e-3
    edge_margin_m: float = 0.06

    def __post_init__(self):
        if not self.candidates or not all(isinstance(poke, Poke) for poke in self.candidates):
            raise ValueError("InfoGainConfig.candidates must be a non-empty tuple of Poke")
        object.__setattr__(self, "candidates", tuple(self.candidates))
        check_number("stop_disagreement_m", self.stop_disagreement_m, minimum=0.0)
        check_int("stop_min_particles", self.stop_min_particles, 0)
        check_int("max_pokes", self.max_pokes, 0)
        if not 0.0 <= check_number("min_weight", self.min_weight) < 1.0:
            raise ValueError(f"min_weight must be in [0, 1), got {self.min_weight}")
        for name in ("contact_tie_m", "edge_spacing_m", "edge_margin_m"):
            check_positive(name, getattr(self, name))


class PokePrediction(NamedTuple):
    """What each particle predicts each candidate poke will feel (C candidates, K particles).

    Attributes:
        travel_m: (C, K) m, gripper travel from the start pose to first touch (the reach
            where the particle touches nothing).
        contact_point_world: (C, K, 3) m, world frame, the first-touch point.
        lever_m: (C, K, 3) m, gripper frame at contact: torque about the gripper origin per
            newton of contact force.
        touches: (C, K) whether the particle touches within the poke's reach.
    """

    travel_m: np.ndarray
    contact_point_world: np.ndarray
    lever_m: np.ndarray
    touches: np.ndarray

    def features(self) -> np.ndarray:
        """(C, K, 7) m: φ = (travel, contact point, lever arm) per candidate and particle."""
        return np.concatenate(
            [self.travel_m[..., None], self.contact_point_world, self.lever_m], axis=-1
        )


def disagreement_m(features: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """D = sqrt(Σ_k w_k ‖φ_k − φ̄‖²) per candidate (see the module docstring), m.

    Args:
        features: (C, K, F) predicted feel φ per candidate and particle, m.
        weights: (K,) particle weights, summing to 1.
    """
    mean = np.einsum("k,ckf->cf", weights, features)
    squared = np.sum((features - mean[:, None]) ** 2, axis=-1)
    return np.sqrt(np.maximum(squared @ weights, 0.0))


class InfoGainPolicy:
    """Active touch: the most disputed candidate poke, until the particles agree (module doc).

    Args:
        config: The candidates and the stopping rule.
    """

    name = "info-gain"

    def __init__(self, config: InfoGainConfig = InfoGainConfig()):
        self.config = config
        self._scene: Scene | None = None
        self._made: list[int] = []

    def reset(self, scene: Scene, rng: np.random.Generator | None = None, budget: int = 3) -> None:
        """Starts an episode: the known meshes, and each candidate's start pose.

        Args:
            scene: The object and environment meshes.
            rng: Unused (the policy is deterministic); accepted like every policy's.
            budget: Unused: the evaluation stops the policy at its budget (its own
                ``max_pokes`` caps it too).

        Raises:
            ValueError: If a candidate's target is not above the environment.
        """
        self._scene = scene
        self._made = []
        candidates = self.config.candidates
        targets = _surface_points(scene.environment_mesh, [poke.target_xy_m for poke in candidates])
        self._world_T_start = np.stack(
            [poke.start_pose(target) for poke, target in zip(candidates, targets, strict=True)]
        )
        self._directions = np.stack([poke.direction_world for poke in candidates])
        self._reach_m = np.array(
            [POKE_START_DISTANCE_M + poke.travel_limit_m for poke in candidates]
        )
        mesh = scene.environment_mesh
        edges = _edge_points(mesh, self.config.edge_spacing_m)
        low = targets[:, :2].min(axis=0) - self.config.edge_margin_m
        high = targets[:, :2].max(axis=0) + self.config.edge_margin_m
        near = np.all((edges[:, :2] >= low) & (edges[:, :2] <= high), axis=1)
        self._environment_points = np.concatenate([np.asarray(mesh.vertices), edges[near]])

    def predict(self, gripper_T_object_rest: np.ndarray) -> PokePrediction:
        """What every candidate would feel for each of K rest poses.

        Args:
            gripper_T_object_rest: (K, 4, 4) rest poses o_r^k.
        """
        if self._scene is None:
            raise RuntimeError("InfoGainPolicy: predict() before reset(); call reset() first")
        rest = np.asarray(gripper_T_object_rest, float).reshape(-1, 4, 4)
        count, particles = len(self._world_T_start), len(rest)
        world_T_object = np.matmul(self._world_T_start[:, None], rest[None])  # (C, K, 4, 4)
        directions = np.repeat(self._directions, particles, axis=0)
        hit = free_travel(
            self._scene.object_mesh,
            world_T_object.reshape(-1, 4, 4),
            self._scene.environment_mesh,
            directions,
            tie_m=self.config.contact_tie_m,
            environment_points=self._environment_points,
            cull=True,
        )
        travel = hit.travel_m.reshape(count, particles)
        reach = self._reach_m[:, None]
        touches = np.isfinite(travel) & (travel <= reach)
        travel = np.where(touches, np.maximum(travel, 0.0), reach)
        # The gripper at contact (or at the end of the move): the start moved along d.
        world_R_gripper = self._world_T_start[:, :3, :3]  # (C, 3, 3)
        world_t_gripper = (
            self._world_T_start[:, None, :3, 3] + travel[..., None] * self._directions[:, None]
        )
        contact = hit.contact_point_world.reshape(count, particles, 3)
        contact = np.where(touches[..., None], contact, world_t_gripper)
        normal = hit.contact_normal_world.reshape(contact.shape)
        normal = np.where(touches[..., None] & np.isfinite(normal), normal, 0.0)
        # p = g⁻¹ c and n in the gripper frame: rows of world_R_gripperᵀ.
        gripper_p_contact = np.einsum("cji,ckj->cki", world_R_gripper, contact - world_t_gripper)
        gripper_n = np.einsum("cji,ckj->cki", world_R_gripper, normal)
        lever = np.cross(gripper_p_contact, gripper_n)
        return PokePrediction(travel, contact, lever, touches)

    def disagreements(self, estimate: Estimate) -> np.ndarray:
        """(C,) m, the disagreement D of every candidate under ``estimate``'s particles."""
        rest, weights = self.scored_particles(estimate)
        return disagreement_m(self.predict(rest).features(), weights)

    def observe(self, observation: Observation) -> None:
        """Unused: the particles carry what the score needs."""

    def next_poke(self, estimate: Estimate, pokes_done: int) -> Poke | None:
        """The most disputed candidate not yet made, or None to insert now.

        Args:
            estimate: The estimator's latest output; its particles (or, without any, its
                rest pose alone, which never disagrees) are the hypotheses.
            pokes_done: How many pokes this episode has made so far.
        """
        config = self.config
        if pokes_done >= config.max_pokes or len(self._made) == len(config.candidates):
            return None
        rest, weights = self.scored_particles(estimate)
        scores = disagreement_m(self.predict(rest).features(), weights)
        scores[self._made] = -np.inf
        best = int(np.argmax(scores))
        agree = scores[best] < config.stop_disagreement_m
        if agree and len(weights) >= config.stop_min_particles:
            return None
        self._made.append(best)
        return config.candidates[best]

    def scored_particles(self, estimate: Estimate) -> tuple[np.ndarray, np.ndarray]:
        """(K, 4, 4) rest poses and (K,) renormalised weights of the particles above ``min_weight``.

        The estimate's rest pose alone, weight 1, where no particle is above it.
        """
        particles = [p for p in estimate.particles if p.weight > self.config.min_weight]
        if not particles:
            return estimate.gripper_T_object_rest[None], np.ones(1)
        weights = np.array([p.weight for p in particles], float)
        rest = np.stack([p.gripper_T_object_rest for p in particles])
        return rest, weights / weights.sum()


def _surface_points(environment_mesh, targets_xy) -> np.ndarray:
    """(N, 3) m, world frame: the environment's top surface under each target (x, y).

    That is the point :meth:`TactileWorld.poke` aims the approach axis at.
    """
    xy = np.asarray(targets_xy, float).reshape(-1, 2)
    top = environment_mesh.bounds[1, 2] + 0.05
    origins = np.column_stack([xy, np.full(len(xy), top)])
    down = np.broadcast_to([0.0, 0.0, -1.0], origins.shape)
    hits, index, _ = environment_mesh.ray.intersects_location(origins, down, multiple_hits=False)
    points = np.full((len(xy), 3), np.nan)
    points[index] = hits
    missing = np.flatnonzero(np.isnan(points[:, 0]))
    if len(missing):
        raise ValueError(f"poke target {tuple(xy[missing[0]])} is not above the environment")
    return points


def _edge_points(mesh, spacing_m: float, min_angle_rad: float = np.deg2rad(30.0)) -> np.ndarray:
    """(M, 3) m, world frame: points every ``spacing_m`` along the mesh's sharp convex edges.

    The edges' ends are left out (they are vertices).
    """
    sharp = mesh.face_adjacency_convex & (mesh.face_adjacency_angles > min_angle_rad)
    ends = np.asarray(mesh.vertices)[mesh.face_adjacency_edges[sharp]]  # (E, 2, 3)
    points = []
    for start, end in ends:
        count = int(np.linalg.norm(end - start) // spacing_m)
        fractions = np.arange(1, count + 1) / (count + 1)
        points.append(start + fractions[:, None] * (end - start))
    return np.concatenate(points) if points else np.zeros((0, 3))
