"""The Gymnasium environment: tactile peg insertion with the estimator in the loop.

::

    import gymnasium as gym
    import tacgraph_gym  # registers every id in tacgraph_gym.ENV_IDS

    env = gym.make("TacGraph/PegInsertion-v0", object="wrench", max_pokes=3)
    observation, info = env.reset(seed=0)
    observation, reward, terminated, truncated, info = env.step(env.action_space.sample())
    env.close()

In worker processes (SB3's ``SubprocVecEnv``, ``make_vec_env(..., vec_env_cls=SubprocVecEnv)``)
name the id as ``"tacgraph_gym:TacGraph/PegInsertion-v0"``: Gymnasium then imports the package,
which registers the ids, in each worker.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from estimation.config_checks import check_fields
from estimation.geometry.se3 import transform_points
from estimation.interface import Estimate
from estimation.registry import ESTIMATORS, make_estimator
from estimation.validate import (
    check_choice,
    check_int,
    check_number,
    check_output_dir,
    check_positive,
    check_seed,
)
from tacgraph_gym.envs.episode import EpisodeRunner, EpisodeStep
from tacgraph_gym.envs.observation import (
    estimate_observation,
    float_observation_space,
    tactile_image_observation,
    tactile_image_space,
)
from tacgraph_gym.provenance import provenance
from tacgraph_gym.sim.camera import CameraConfig
from tacgraph_gym.sim.insertion import InsertionResult
from tacgraph_gym.sim.objects import TRAIN_OBJECTS
from tacgraph_gym.sim.poke_catalogue import CANONICAL_POKES
from tacgraph_gym.sim.pokes import (
    DEFAULT_POKE_REGION_M,
    MAX_FORCE_THRESHOLD_N,
    POKE_ACTION_DIM,
    Poke,
)
from tacgraph_gym.sim.procedural import peg_names
from tacgraph_gym.sim.scene_figure import annotate_scene
from tacgraph_gym.sim.world import TactileWorld, WorldConfig
from tacgraph_gym.tactile.markers import STREAM_FRAMES
from tacgraph_gym.tactile.pad import GelPadConfig
from tacgraph_gym.tactile.source import (
    TACTILE_SOURCES,
    default_tactile_source,
    make_tactile_source,
)

__all__ = [
    "COMMIT_THRESHOLD",
    "OBJECT_SETS",
    "PegInsertionConfig",
    "PegInsertionDiscreteEnv",
    "PegInsertionEnv",
    "decode_action",
]


#: Object names that stand for a set: each reset draws one of its objects.
OBJECT_SETS: dict[str, tuple[str, ...]] = {
    "procedural-train": peg_names("train"),
    "procedural-test": peg_names("test"),
    "training": TRAIN_OBJECTS + peg_names("train"),
}

#: ``action[4]`` above this commits (see :func:`decode_action`).
COMMIT_THRESHOLD = 0.8


def decode_action(
    action: np.ndarray,
    force_threshold_n: float,
    region_m: tuple[tuple[float, float], tuple[float, float]] = DEFAULT_POKE_REGION_M,
    commit_threshold: float = COMMIT_THRESHOLD,
) -> Poke | None:
    """The poke a continuous action in [-1, 1]^5 asks for, or None for a commit.

    ``action[:4]`` is the poke (:meth:`Poke.from_action` over ``region_m``, world frame, m);
    ``action[4] > commit_threshold`` commits to the insertion. The env and trained policies
    decode alike.
    """
    if action[POKE_ACTION_DIM] > commit_threshold:
        return None
    return Poke.from_action(
        action[:POKE_ACTION_DIM], region_m=region_m, force_threshold_n=force_threshold_n
    )


@dataclass(frozen=True)
class PegInsertionConfig:
    """Everything that defines a PegInsertion env.

    ``gymnasium.make`` takes its fields as keyword arguments (and records them in
    ``env.spec.kwargs``).

    Attributes:
        object: A built-in object name (``tacgraph_gym.sim.objects.OBJECT_NAMES``), a
            procedural peg's (``procedural-train-012``), a path to a watertight mesh in metres,
            or a set: ``procedural-train``, ``procedural-test``, or ``training`` (the paper's
            three training objects and the procedural training set); each reset then draws
            one of the set (:data:`OBJECT_SETS`) from ``np_random``.
        estimator: A name from :data:`estimation.registry.ESTIMATORS`.
        estimator_kwargs: Passed to the estimator, e.g. ``{"config": TacGraphConfig(particles=4)}``
            (copied).
        tactile: A name from :data:`tacgraph_gym.tactile.source.TACTILE_SOURCES`; default
            ``learned`` where the trained models are present (they ship), else ``oracle``.
        tactile_kwargs: Passed to the tactile source, e.g. ``{"config": OracleNoiseConfig()}``
            (copied). With ``{"config": LearnedSourceConfig(marker_field="tracked")}`` the
            world streams at least three pad images a poke for the marker tracker.
        vision: Add the external camera's cloud at t = 0 (the paper's vision+tactile regime).
        max_pokes: Pokes per episode (the budget); the poke that reaches it also inserts (0:
            the first step inserts).
        clearance_mm: The fixture's total clearance, mm (the hole is the object's
            cross-section grown by half of it on every side).
        commit_threshold: The continuous env commits when ``action[4]`` exceeds this, in
            [-1, 1): at 0.8 a uniformly random action commits one time in ten.
        score_steps: Score every step's estimate against the truth for ``info``
            (``add_mm``, ``contact_error_mm``, ``force_error_n``); False scores only the
            last step of an episode (training reads none of it, and scoring costs up to
            25 ms a step).
        poke_force_threshold_n: Every poke stops at this grasp force, N.
        tactile_images: Add both pads' RGB images to the observation.
        tactile_image_stride: The images keep every n-th pixel row and column (2: a 120 x 160
            pad gives 60 x 80).
        information_weight: Reward per nat of pose-entropy drop (see the env's Rewards).
        max_information_nats: The entropy drop of one poke is clipped to +- this, nats.
        poke_cost: Reward subtracted for each poke.
        success_bonus: Reward for a successful insertion.
        render_size_px: (H, W) of ``render()``.
        render_camera: Viewpoint of ``render()`` (distance, yaw, pitch); it looks at the true
            object's centre.
        world: The world's other settings; its ``object``, ``vision`` and
            ``env.clearance_m`` are replaced by the fields above.
        record_dir: Write every finished episode to this folder as an HDF5 recording
            (:mod:`tacgraph_gym.envs.recording`; policy ``"env"``, seed this env's episode
            count from 0, so one env's recordings replay together; the world's grasp seed and
            the ``reset`` seed are kept beside it); None records nothing.

    Raises:
        ValueError: For an unknown estimator or tactile source (the message lists the known
            ones) or a value out of range.
    """

    object: str | os.PathLike = "cylinder"
    estimator: str = "tacgraph"
    estimator_kwargs: dict[str, Any] = field(default_factory=dict)
    tactile: str = field(default_factory=default_tactile_source)
    tactile_kwargs: dict[str, Any] = field(default_factory=dict)
    vision: bool = False
    max_pokes: int = 3
    clearance_mm: float = 3.0
    commit_threshold: float = COMMIT_THRESHOLD
    score_steps: bool = True
    poke_force_threshold_n: float = 3.0
    tactile_images: bool = False
    tactile_image_stride: int = 2
    information_weight: float = 1.0
    max_information_nats: float = 10.0
    poke_cost: float = 1.0
    success_bonus: float = 10.0
    render_size_px: tuple[int, int] = (480, 640)
    render_camera: CameraConfig = field(
        default_factory=lambda: CameraConfig(distance_m=0.2, yaw_deg=10.0, pitch_deg=-20.0)
    )
    world: WorldConfig = field(default_factory=WorldConfig)
    record_dir: str | None = None

    def __post_init__(self):
        # Every field's type (flags, the render size, the nested configs), and the size > 0.
        check_fields(self, positive=("render_size_px",))
        check_choice("estimator", self.estimator, ESTIMATORS)
        check_choice("tactile source", self.tactile, TACTILE_SOURCES)
        for name in ("estimator_kwargs", "tactile_kwargs"):
            value = getattr(self, name)
            if not isinstance(value, Mapping) or not all(isinstance(k, str) for k in value):
                raise ValueError(f"{name} must be a dict with str keys, got {value!r}")
            object.__setattr__(self, name, dict(value))  # a copy the caller cannot change
        check_int("max_pokes", self.max_pokes, 0)
        check_int("tactile_image_stride", self.tactile_image_stride, 1)
        for name in ("information_weight", "poke_cost", "success_bonus"):
            check_number(name, getattr(self, name))
        for name in ("poke_force_threshold_n", "max_information_nats", "clearance_mm"):
            check_positive(name, getattr(self, name))
        if self.poke_force_threshold_n > MAX_FORCE_THRESHOLD_N:
            raise ValueError(
                f"poke_force_threshold_n must be at most {MAX_FORCE_THRESHOLD_N:g} N, got "
                f"{self.poke_force_threshold_n}"
            )
        if not -1.0 <= check_number("commit_threshold", self.commit_threshold) < 1.0:
            raise ValueError(f"commit_threshold must be in [-1, 1), got {self.commit_threshold}")
        if self.record_dir is not None:
            object.__setattr__(
                self, "record_dir", str(check_output_dir("record_dir", self.record_dir))
            )

    def world_config(self, object_spec: str | os.PathLike | None = None) -> WorldConfig:
        """The world of this env, holding ``object_spec`` (default: ``object``)."""
        env = dataclasses.replace(self.world.env, clearance_m=1e-3 * self.clearance_mm)
        held = self.object if object_spec is None else object_spec
        world = dataclasses.replace(self.world, object=held, vision=bool(self.vision), env=env)
        source = self.tactile_kwargs.get("config")
        if (
            getattr(source, "marker_field", None) == "tracked"
            and world.pad_stream_frames < STREAM_FRAMES
        ):
            # The tracker follows a poke's shear through the images the pads stream.
            world = dataclasses.replace(world, pad_stream_frames=STREAM_FRAMES)
        return world


def _with_world_pads(config: PegInsertionConfig) -> dict[str, Any]:
    """The tactile source's kwargs, the learned source told the world's own sensors.

    A learned source left at the default pads is given the world's (their rest images), as a
    robot calibrates its own sensors; one given other pads than the world's is refused.

    Raises:
        ValueError: For a learned source whose pads differ from the world's.
    """
    kwargs = dict(config.tactile_kwargs)
    world = config.world
    if config.tactile != "learned" or (world.pad == GelPadConfig() and world.right_pad is None):
        return kwargs
    from tacgraph_gym.tactile.learned import LearnedSourceConfig

    learned = kwargs.get("config", LearnedSourceConfig())
    pads = (world.pad, world.right_pad or world.pad)
    if learned.pads == pads:
        return kwargs
    if learned.pad != GelPadConfig() or learned.right_pad is not None:
        raise ValueError(
            "the learned source's pads differ from the world's: give LearnedSourceConfig("
            "pad=world.pad, right_pad=world.right_pad), or leave them at their defaults"
        )
    kwargs["config"] = dataclasses.replace(learned, pad=world.pad, right_pad=world.right_pad)
    return kwargs


@dataclass
class _Episode:
    """Mutable per-episode state: the latest step and what the rewards need."""

    step: EpisodeStep
    log_det: float | None
    world_seed: int = 0
    steps: list[EpisodeStep] = field(default_factory=list)
    reset_seed: int | None = None
    pokes_used: int = 0
    done: bool = False
    final_render: np.ndarray | None = None
    last_poke: Poke | None = None


class PegInsertionEnv(gym.Env):
    """Tactile peg insertion: poke the held object to cut pose uncertainty, then insert.

    ## Description

    A parallel-jaw gripper with two gel pads holds an object in an elastic grasp
    (:class:`~tacgraph_gym.sim.world.TactileWorld`). Each step either pokes the object against a
    known plate-and-step environment or commits to an open-loop insertion into a fixture
    with ``clearance_mm`` of clearance (3 mm by default), placed from the estimator's
    rest-pose estimate. The estimator
    (TacGraph by default) is updated after every poke with the tactile source's
    measurements; its estimate, expressed in the gripper frame, is what the agent observes.
    The paper's protocol is three fixed pokes, then insert; an active-touch policy chooses
    where and how to poke, and when to stop.

    ## Action Space

    ``Box(-1, 1, (5,), float32)``: ``[tilt, azimuth, target_x, target_y, commit]``. The first
    four are :meth:`tacgraph_gym.sim.pokes.Poke.from_action`'s: tilt from vertical over
    [0, 35] deg, azimuth over [-180, 180] deg, the aim point over the environment's poke
    region (x in [-30, 30] mm, y in [-40, 40] mm for the built-in one).
    ``commit > commit_threshold`` (0.8 by default) inserts now, without poking: a uniformly
    random action commits one time in ten (at a threshold of 0, half of all random and early
    policy actions ended the episode at once). Actions must be finite and within [-1, 1]
    (``ValueError`` otherwise). ``PegInsertionDiscrete-v0`` has ``Discrete(8)`` instead
    (:class:`PegInsertionDiscreteEnv`).

    ## Observation Space

    A flat ``Dict`` of ``float32`` ``Box`` es (SB3 takes no nested dicts), all in the gripper
    frame, after the latest step (t = 0 after ``reset``):

    | key | shape | unit | bounds | meaning |
    |---|---|---|---|---|
    | ``rest_translation_m`` | (3,) | m | ±0.3 | translation of the rest-pose estimate o_r* |
    | ``rest_rotation_6d`` | (6,) | – | ±1 | rotation of o_r*, 6-D (1) |
    | ``rest_log_variance`` | (6,) | ln rad², ln m² | [−30, 5] | rest covariance, log-diagonal (2) |
    | ``particle_spread_m`` | (1,) | m | [0, 0.3] | √Σ w_k ‖t_k − t*‖² (3) |
    | ``particle_spread_rad`` | (1,) | rad | [0, π] | √Σ w_k θ(R*ᵀ R_k)² (3) |
    | ``weight_entropy`` | (1,) | – | [0, 1] | −Σ w_k ln w_k / ln K (4) |
    | ``contact_point_m`` | (3,) | m | ±0.3 | estimated contact point c_t (5) |
    | ``contact_force_n`` | (3,) | N | ±50 | estimated contact force f_t on the object (5) |
    | ``grasp_wrench`` | (6,) | N, N·m | ±50, ±5 | measured grasp wrench w_t (6) |
    | ``in_contact`` | (1,) | – | {0, 1} | contact detected by the tactile source, b_t |
    | ``pokes_used`` | (1,) | – | [0, max(max_pokes, 1)] | pokes made so far |
    | ``pokes_left`` | (1,) | – | [0, max(max_pokes, 1)] | pokes the budget still allows |
    | ``tactile_left`` | (60, 80, 3) uint8 | – | [0, 255] | left pad's RGB image (7) |
    | ``tactile_right`` | (60, 80, 3) uint8 | – | [0, 255] | right pad's RGB image (7) |

    (1) The rotation's first two columns (the object's x axis, then its y axis, in the
    gripper frame): continuous, unlike a rotation vector, which jumps at π.
    (2) ln of the diagonal of the estimator's rest covariance, rotation (rad²) then
    translation (m²); 5 ("unknown") when the estimator gives none.
    (3) The particles' weighted RMS distance and angle from the estimate (t*, R*), over
    their normalised weights w_k; the angle is not reduced by the object's symmetries.
    (4) Over K particles: 0 when one holds all the weight, 1 when uniform; 0 for K ≤ 1.
    (5) At the latest step; 0 when the estimate has no contact there.
    (6) Force, then torque about the gripper origin, as the tactile source measured it.
    (7) Only with ``tactile_images=True``: every ``tactile_image_stride``-th pixel of the
    pad's image at the latest step (60 x 80 at the default stride 2); (H, W, 3), so SB3's
    ``MultiInputPolicy`` gives each a CNN.

    Values beyond the bounds are clipped to them, and NaN (a diverged estimator) becomes 0,
    so every observation lies in the space.

    ## Rewards

    With u_t = ln det Σ_t, Σ_t the estimator's rest-pose covariance after step t::

        r_t = information_weight * clip((u_{t-1} - u_t) / 2, ±max_information_nats)   (a poke)
              - poke_cost                                                          (a poke)
              + success_bonus                                   (a successful insertion)

    (u_{t-1} - u_t) / 2 is the drop in the differential entropy of the Gaussian rest-pose
    posterior, in nats: the information the poke gave about the pose. It is chosen over the
    particle spread because it needs no exchange rate between metres and radians (a change
    of units shifts ln det by a constant, which the difference cancels), it exists for any
    number of particles (K = 1 too) and any estimator that reports a covariance, and it is
    TacGraph's own uncertainty (iSAM2's marginal). It describes the winning particle's mode
    only; the competition between particles shows in ``particle_spread_*`` and
    ``weight_entropy``, and a wrong winner is what the success bonus penalises. The term is
    0 when either covariance is missing. A step's terms are in ``info["reward_terms"]``
    (``information``, ``poke_cost``, ``success_bonus``); they sum to the reward.

    ## Starting State

    A new random grasp (position along the object, rotation about the closing axis, squeeze)
    from a seed drawn from ``self.np_random``, no contact, the estimator reset with the
    t = 0 observation. The estimator's and the tactile noise's generators are drawn from
    ``self.np_random`` too: the same seed and actions give the same episode, bit for bit.

    ## Episode End

    Terminated after the insertion: on a commit, or after the ``max_pokes``-th poke (which
    inserts at once; with ``max_pokes=0`` every action inserts, without poking). Never
    truncated: an episode has at most ``max(max_pokes, 1)`` steps.
    ``step`` before ``reset`` or after the end raises ``RuntimeError`` (the env enforces the
    order itself, so it is registered without Gymnasium's ``OrderEnforcing``).

    ## Info

    After ``reset`` and every step: ``truth`` (``gripper_T_object_rest``, ``world_T_object``,
    ``contact_point_world``, ``contact_force_world`` (None without contact), ``in_contact``),
    the estimator's errors (every step with ``score_steps``, else the last step only, None
    before it) ``add_mm`` (ADD of the object pose o_t over
    :data:`~tacgraph_gym.envs.episode.ADD_POINTS` surface points,
    up to the object's symmetries), ``contact_error_mm`` and ``force_error_n`` (None unless
    both the truth and the estimate have a contact), ``estimate_trusted``, ``pokes_used``;
    after a step also ``poke`` (the poke made, as a dict, or None) and ``reward_terms``;
    at the end ``insertion`` (``success``, ``max_force_n``, ``depth_m``) and
    ``is_success`` (SB3's success-rate key).

    ## Arguments

    ``gymnasium.make("TacGraph/PegInsertion-v0", render_mode=None, **fields)`` with any field
    of :class:`PegInsertionConfig`, or ``config=PegInsertionConfig(...)`` (fields given beside
    it replace its own). The ones that shape an episode, with their defaults:

    | field | default | meaning |
    |---|---|---|
    | ``object`` | ``"cylinder"`` | built-in or procedural name, mesh path (m), or a set |
    | ``estimator``, ``estimator_kwargs`` | ``"tacgraph"``, ``{}`` | the estimator in the loop |
    | ``tactile``, ``tactile_kwargs`` | ``learned`` (else ``oracle``), ``{}`` | tactile source |
    | ``vision`` | False | add the camera's cloud at t = 0 |
    | ``max_pokes`` | 3 | the poke budget: pokes before the insertion is forced |
    | ``clearance_mm`` | 3.0 | the fixture's total clearance, mm |
    | ``commit_threshold`` | 0.8 | ``action[4]`` above it commits (continuous env) |
    | ``score_steps`` | True | score every step for ``info`` (False: only the last) |
    | ``poke_force_threshold_n`` | 3.0 N | every poke stops at this grasp force |
    | ``tactile_images``, ``tactile_image_stride`` | False, 2 | add the pads' images, strided |
    | ``information_weight``, ``max_information_nats`` | 1.0, 10.0 nats | the information term |
    | ``poke_cost``, ``success_bonus`` | 1.0, 10.0 | the other reward terms |
    | ``render_size_px``, ``render_camera`` | (480, 640), 0.2 m at 10°, −20° | ``render()`` |

    ``render_mode="rgb_array"``: ``render()`` returns an (H, W, 3) uint8
    image of the scene at the latest step, the estimated object (yellow-olive) and contact
    (purple) drawn beside the true ones (green, red) as in the paper's figures, with a legend,
    a 20 mm scale bar at the object, the estimate's ADD and contact error, and the last poke's
    direction; after the end, the scene at the end of the insertion's descent, with its
    outcome, peak force, tip depth and the final ADD.

    Fewer particles make each update faster, e.g.
    ``estimator_kwargs={"config": TacGraphConfig(particles=4)}`` (``tacgraph bench`` times
    the update by K).

    ## Version History

    * v0: Initial version.

    Raises:
        ValueError: For a bad config field or render mode.
        TypeError: For an unknown keyword.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(
        self,
        render_mode: str | None = None,
        config: PegInsertionConfig | None = None,
        **fields,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        if config is not None and not isinstance(config, PegInsertionConfig):
            raise ValueError(f"config must be a PegInsertionConfig, got {type(config).__name__}")
        self.config = dataclasses.replace(config or PegInsertionConfig(), **fields)
        self.render_mode = render_mode
        self._closed = False
        self._recorded = 0  # episodes written to record_dir
        self._episode: _Episode | None = None
        self._object_set = OBJECT_SETS.get(str(self.config.object))
        held = self.config.object if self._object_set is None else self._object_set[0]
        self._world = TactileWorld(self.config.world_config(held))
        try:
            cfg = self.config
            estimator = make_estimator(cfg.estimator, **cfg.estimator_kwargs)
            source = make_tactile_source(cfg.tactile, **_with_world_pads(cfg))
            self._runner = EpisodeRunner(self._world, source, estimator)
        except BaseException:
            self._world.close()
            raise
        self.action_space = self._make_action_space()
        self.observation_space = self._make_observation_space()

    # ------------------------------------------------------------------------- Gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Grasps the object anew and resets the estimator; returns (observation, info).

        Raises:
            ValueError: For a seed that is not a non-negative integer or None; the env is
                left as it was, its episode (if any) still under way.
            RuntimeError: On a closed env.
        """
        self._check_open()
        seed = check_seed("reset(seed=...)", seed)
        super().reset(seed=seed)
        if self._object_set is not None:
            self._hold(self._object_set[int(self.np_random.integers(len(self._object_set)))])
        world_seed = int(self.np_random.integers(2**32))
        tactile_rng = np.random.default_rng(self.np_random.integers(2**63))
        estimator_rng = np.random.default_rng(self.np_random.integers(2**63))
        self._episode = None
        step = self._runner.reset(world_seed, tactile_rng, estimator_rng)
        self._episode = _Episode(step, _log_det(step.estimate), world_seed, [step], seed)
        return self._observation(), self._info()

    def step(self, action):
        """Pokes (or inserts, on a commit or the last allowed poke); see the class docstring."""
        episode = self._check_episode("step")
        poke = self._poke_from_action(action)
        cfg = self.config
        if episode.pokes_used >= cfg.max_pokes:
            poke = None  # only with max_pokes = 0: no poke is allowed, so every step inserts
        terms = {"information": 0.0, "poke_cost": 0.0, "success_bonus": 0.0}
        if poke is not None:
            step = self._runner.poke(poke)
            log_det = _log_det(step.estimate)
            if log_det is not None and episode.log_det is not None:
                nats = 0.5 * (episode.log_det - log_det)
                nats = float(np.clip(nats, -cfg.max_information_nats, cfg.max_information_nats))
                terms["information"] = cfg.information_weight * nats
            terms["poke_cost"] = -cfg.poke_cost
            episode.step = step
            if cfg.record_dir is not None:  # only a recording needs the earlier steps
                episode.steps.append(step)
            episode.log_det = log_det if log_det is not None else episode.log_det
            episode.pokes_used += 1
            episode.last_poke = poke
        insertion = None
        if poke is None or episode.pokes_used >= cfg.max_pokes:
            insertion = self._runner.insert()
            if self.render_mode == "rgb_array":
                episode.final_render = self._render_insertion(insertion)
            episode.done = True
            if cfg.record_dir is not None:
                self._record(episode, insertion)
            if insertion.success:
                terms["success_bonus"] = cfg.success_bonus
        reward = terms["information"] + terms["poke_cost"] + terms["success_bonus"]
        info = self._info()
        info["poke"] = None if poke is None else dataclasses.asdict(poke)
        info["reward_terms"] = terms
        if insertion is not None:
            info["insertion"] = dataclasses.asdict(insertion)
            info["is_success"] = insertion.success
        return self._observation(), float(reward), episode.done, False, info

    def render(self) -> np.ndarray | None:
        """The scene at the latest step with the estimate beside the truth (rgb_array mode)."""
        if self.render_mode is None:
            gym.logger.warn(
                "render() was called without a render mode; "
                'make the env with render_mode="rgb_array"'
            )
            return None
        episode = self._check_episode("render", allow_done=True)
        if episode.final_render is not None:
            return episode.final_render.copy()
        return self._render_latest()

    def close(self) -> None:
        """Releases the simulator. Safe to call twice."""
        if not self._closed:
            self._world.close()
            self._episode = None
            self._closed = True

    @property
    def object_name(self) -> str:
        """The object held in this episode (a set's draw, or the configured object)."""
        return self._world.object.name

    def _hold(self, object_spec: str) -> None:
        """Builds the world around another object (the first reset of each new draw)."""
        if object_spec == self._world.config.object:
            return
        self._episode = None
        world = TactileWorld(self.config.world_config(object_spec))
        self._world.close()
        self._world = world
        self._runner = EpisodeRunner(world, self._runner.source, self._runner.estimator)

    # ------------------------------------------------------------------------- actions
    def _make_action_space(self) -> spaces.Space:
        return spaces.Box(-1.0, 1.0, (POKE_ACTION_DIM + 1,), np.float32)

    def _poke_from_action(self, action) -> Poke | None:
        """The poke an action asks for, or None for a commit.

        Raises:
            ValueError: For an action of the wrong shape, not finite, or outside [-1, 1].
        """
        kind = np.asarray(action).dtype.kind
        if kind not in "fiu":  # strings, bools, complex numbers and objects are not actions
            raise ValueError(
                f"action must be an array of {POKE_ACTION_DIM + 1} real numbers, got "
                f"{np.asarray(action).dtype} {action!r}"
            )
        a = np.asarray(action, dtype=float)
        if a.shape != (POKE_ACTION_DIM + 1,):
            raise ValueError(f"action must have shape ({POKE_ACTION_DIM + 1},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a}")
        if np.any(np.abs(a) > 1.0 + 1e-6):
            raise ValueError(f"action must lie in [-1, 1]^{POKE_ACTION_DIM + 1}, got {a}")
        return decode_action(
            a,
            self.config.poke_force_threshold_n,
            self._world.environment.poke_region_m,
            self.config.commit_threshold,
        )

    # ------------------------------------------------------------------------- observation
    def _make_observation_space(self) -> spaces.Dict:
        items = dict(float_observation_space(self.config.max_pokes).spaces)
        if self.config.tactile_images:
            resolution_px = self._world.config.pad.resolution_px
            for side in ("left", "right"):  # a space each: each draws its own samples
                items[f"tactile_{side}"] = tactile_image_space(
                    resolution_px, self.config.tactile_image_stride
                )
        return spaces.Dict(items)

    def _observation(self) -> dict[str, np.ndarray]:
        episode = self._latest()
        step = episode.step
        space = cast(spaces.Dict, self.observation_space)
        pokes_left = max(0, self.config.max_pokes - episode.pokes_used)
        observation = estimate_observation(
            step.estimate, step.observation, episode.pokes_used, space, pokes_left
        )
        if self.config.tactile_images:
            observation |= tactile_image_observation(step.frame, self.config.tactile_image_stride)
        return observation

    # ------------------------------------------------------------------------- info
    def _info(self) -> dict[str, Any]:
        episode = self._latest()
        frame, estimate = episode.step.frame, episode.step.estimate
        truth = frame.truth
        scored = self.config.score_steps or episode.done
        errors = episode.step.errors if scored else None
        return {
            "truth": {
                "gripper_T_object_rest": truth.gripper_T_object_rest.copy(),
                "world_T_object": truth.world_T_object.copy(),
                "contact_point_world": _copy_or_none(truth.contact_point_world),
                "contact_force_world": _copy_or_none(truth.contact_force_world),
                "in_contact": frame.in_contact,
            },
            "add_mm": None if errors is None else errors.add_mm,
            "contact_error_mm": None if errors is None else errors.contact_error_mm,
            "force_error_n": None if errors is None else errors.force_error_n,
            "estimate_trusted": bool(estimate.trusted),
            "pokes_used": episode.pokes_used,
        }

    # ------------------------------------------------------------------------- helpers
    def _render_latest(self) -> np.ndarray:
        """The latest step's scene, annotated (:mod:`tacgraph_gym.sim.scene_figure`)."""
        episode = self._latest()
        step = episode.step
        frame, estimate = step.frame, step.estimate
        center = transform_points(frame.truth.world_T_object, self._world.object.mesh.centroid)
        height, width = self.config.render_size_px
        target = (float(center[0]), float(center[1]), float(center[2]))
        rgb = self._world.render_scene(
            frame,
            width_px=int(width),
            height_px=int(height),
            camera=self.config.render_camera,
            target_world_m=target,
            estimate_world_T_object=estimate.world_T_object,
            estimate_contact_world=estimate.contact_point_world,
        )
        errors = step.errors
        lines = [f"ADD {errors.add_mm:.2f} mm"]
        if errors.contact_error_mm is not None:
            lines.append(f"contact {errors.contact_error_mm:.2f} mm")
        poke = episode.last_poke if frame.t > 0 else None
        return annotate_scene(
            rgb,
            self._world.scene_camera(int(width), int(height), self.config.render_camera, target),
            f"{self.object_name}, t = {frame.t}, pokes {episode.pokes_used} of "
            f"{self.config.max_pokes}",
            lines,
            scale_at_world_m=center,
            poke_direction_world=None if poke is None else poke.direction_world,
            poke_end_world_m=None if poke is None else frame.world_T_gripper[:3, 3],
        )

    def _record(self, episode: _Episode, insertion: InsertionResult) -> None:
        """Writes the finished episode into ``record_dir`` (see :class:`PegInsertionConfig`)."""
        from tacgraph_gym.envs.recording import RecordedStep, Recording, write_recording

        cfg = self.config
        self._recorded += 1
        names = {
            "object": self.object_name, "estimator": cfg.estimator,
            "regime": "vision+tactile" if cfg.vision else "tactile", "tactile": cfg.tactile,
            "policy": "env", "budget": cfg.max_pokes, "clearance_mm": cfg.clearance_mm,
            "seed": self._recorded - 1, "world_seed": episode.world_seed,
            "reset_seed": episode.reset_seed,
        }  # fmt: skip
        recording = Recording(
            episode=names,
            object_mesh=self._world.object.mesh,
            environment_mesh=self._world.environment.mesh,
            steps=tuple(RecordedStep(s.frame, s.observation, s.estimate) for s in episode.steps),
            insertion=insertion,
            provenance=provenance("gymnasium.make(..., record_dir=...)"),
            config=json.loads(json.dumps(dataclasses.asdict(cfg), default=str)),
        )
        assert cfg.record_dir is not None
        name = f"{self.object_name}_s{episode.world_seed}_{os.getpid()}_{self._recorded:06d}.h5"
        write_recording(Path(cfg.record_dir) / name, recording)

    def _render_insertion(self, insertion: InsertionResult) -> np.ndarray:
        """The scene at the end of the insertion's descent, with its outcome."""
        episode = self._latest()
        height, width = self.config.render_size_px
        hole = self._world.fixture.world_T_hole[:3, 3]
        target = (float(hole[0]), float(hole[1]), float(hole[2]) + 0.03)
        rgb = self._world.render_scene(
            width_px=int(width), height_px=int(height), camera=self.config.render_camera,
            target_world_m=target,
        )  # fmt: skip
        outcome = "inserted" if insertion.success else "missed"
        return annotate_scene(
            rgb,
            self._world.scene_camera(int(width), int(height), self.config.render_camera, target),
            f"{self.object_name}: {outcome} after {episode.pokes_used} "
            f"poke{'' if episode.pokes_used == 1 else 's'}",
            [
                f"peak force {insertion.max_force_n:.1f} N",
                f"tip depth {1e3 * insertion.depth_m:.1f} mm",
                f"final ADD {episode.step.errors.add_mm:.2f} mm",
            ],
            scale_at_world_m=np.asarray(target),
            estimate=False,
            legend=False,
        )

    def _latest(self) -> _Episode:
        """The episode under way (callers have checked that there is one)."""
        if self._episode is None:
            raise RuntimeError("no episode: call reset() first")
        return self._episode

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("this env is closed; make a new one")

    def _check_episode(self, call: str, allow_done: bool = False) -> _Episode:
        self._check_open()
        if self._episode is None:
            raise RuntimeError(f"{call}() before reset(): call reset() first")
        if self._episode.done and not allow_done:
            raise RuntimeError(
                f"{call}() after the episode ended (the insertion was made): call reset() first"
            )
        return self._episode


class PegInsertionDiscreteEnv(PegInsertionEnv):
    """``PegInsertion-v0`` with a small discrete action set: canonical pokes, or insert.

    ## Action Space

    ``Discrete(8)``: an index into :data:`CANONICAL_POKES` (world frame, the built-in
    environment; stopped at ``poke_force_threshold_n``), or 7 to insert now:

    | action | poke | tilt (deg) | azimuth (deg) | target x, y (mm) |
    |---|---|---|---|---|
    | 0 | ``paper_plate_front_of_wall`` | 20 | 180 | −15, 0 |
    | 1 | ``paper_step_top_edge`` | 25 | 0 | 25, −12 |
    | 2 | ``paper_step_top_side`` | 20 | 90 | 20, 10 |
    | 3 | ``plate_vertical`` | 0 | 0 | −20, 0 |
    | 4 | ``step_top_vertical`` | 0 | 0 | 20, 0 |
    | 5 | ``step_top_minus_y`` | 20 | −90 | 20, −10 |
    | 6 | ``plate_diagonal`` | 25 | −135 | −20, −20 |
    | 7 | insert | | | |

    Actions 0, 1, 2 in turn are the paper's protocol. Anything else (a non-integer, NaN, out
    of range) raises ``ValueError``. Everything else is as in :class:`PegInsertionEnv`.

    ## Version History

    * v0: Initial version.
    """

    def _make_action_space(self) -> spaces.Space:
        return spaces.Discrete(len(CANONICAL_POKES) + 1)

    def _poke_from_action(self, action) -> Poke | None:
        value = np.asarray(action)
        if value.size != 1 or value.dtype.kind not in "iuf":
            raise ValueError(f"action must be one integer, got {action!r}")
        number = value.reshape(()).item()
        if not math.isfinite(number) or number != int(number):
            raise ValueError(f"action must be an integer, got {action!r}")
        index = int(number)
        if not 0 <= index <= len(CANONICAL_POKES):
            raise ValueError(f"action must be in [0, {len(CANONICAL_POKES)}], got {index}")
        if index == len(CANONICAL_POKES):
            return None
        poke = CANONICAL_POKES[index].poke
        return dataclasses.replace(poke, force_threshold_n=self.config.poke_force_threshold_n)


def _log_det(estimate: Estimate) -> float | None:
    """Ln det of the rest covariance, or None when it is missing or not positive definite."""
    if estimate.rest_covariance is None:
        return None
    covariance = np.asarray(estimate.rest_covariance, float)
    if not np.all(np.isfinite(covariance)):
        return None
    sign, log_det = np.linalg.slogdet(covariance)
    return float(log_det) if sign > 0 and np.isfinite(log_det) else None


def _copy_or_none(value: np.ndarray | None) -> np.ndarray | None:
    return None if value is None else np.array(value, dtype=float)
