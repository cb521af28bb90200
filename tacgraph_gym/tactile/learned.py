"""The ``learned`` tactile source: the paper's tactile models run on the simulated pad images.

Where the ``oracle`` source reads the simulator's truth, this one sees only what a real robot
would: both pads' RGB images, each sensor's rest image, and the gripper's opening. The marker
field the models read is either the renderer's (``marker_field="renderer"``, the sim's best
case) or tracked from the images alone (``"tracked"``,
:class:`~tacgraph_gym.tactile.markers.MarkerTracker`): from the rest image's dots, through the
images the pad streamed during the poke (``WorldConfig.pad_stream_frames``; with one frame the
tracker matches from rest alone and loses dots under large shears). The models
(:mod:`estimation.tactile.models`, trained by ``tacgraph train-tactile`` on the three train
objects only) give, per frame:

- ``points_gripper``: each pad's predicted depth map, thresholded and de-projected with the
  pad's pose (as ``tacgraph_gym.tactile.pad`` de-projects the true one), subsampled to
  ``max_points_per_pad``;
- ``in_hand_T``: the displacement model's δ_t;
- ``grasp_wrench``: the wrench model's w_t, and ``in_contact`` its force norm above the
  threshold stored with the wrench model.

As for the oracle, the rest grasp (``frame.t == 0``) is the reference of the displacement and
the wrench: at t = 0 they are the identity and zero and there is no contact, whatever the
models would say (``tacgraph eval-tactile`` measures the models' raw outputs, t = 0
included). Proprioception and the camera cloud are passed through.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from estimation.config_checks import check_fields
from estimation.geometry.se3 import pose_from_rotvec
from estimation.interface import Observation
from estimation.tactile import WEIGHTS_DIR
from estimation.tactile.inputs import deproject
from estimation.tactile.models import TactileModels, TactilePrediction
from estimation.validate import check_choice, check_generator, check_positive_int
from tacgraph_gym.sim.frame import Frame
from tacgraph_gym.tactile.markers import (
    MARKER_FIELDS,
    MarkerTracker,
    MarkerTrackerConfig,
    rest_markers,
)
from tacgraph_gym.tactile.pad import GelPadConfig, PadRenderer
from tacgraph_gym.tactile.source import check_frame, frame_observation, subsample_rows

__all__ = ["LearnedSourceConfig", "LearnedTactileSource", "no_contact_image"]


@dataclass(frozen=True)
class LearnedSourceConfig:
    """The ``learned`` tactile source.

    Attributes:
        weights: Folder of ``depth.pt``, ``displacement.pt`` and ``wrench.pt``; None for the
            weights shipped in ``estimation/tactile/weights``.
        max_points_per_pad: Each pad's predicted contact points are subsampled to at most
            this many (uniformly, without replacement), as the oracle does.
        pad: The pads' sensor; its rest image (nothing touching) is the no-contact image the
            depth model subtracts and the tracker's rest grid (a real sensor takes one).
        right_pad: The right pad's own sensor where it differs; None: ``pad``.
        marker_field: ``"renderer"`` or ``"tracked"`` (see the module docstring).
        tracker: The tracker's settings; None: scaled to the pad's dots.
    """

    weights: str | Path | None = None
    max_points_per_pad: int = 800
    pad: GelPadConfig = field(default_factory=GelPadConfig)
    right_pad: GelPadConfig | None = None
    marker_field: str = "renderer"
    tracker: MarkerTrackerConfig | None = None

    def __post_init__(self) -> None:
        check_fields(self)  # every field's type (estimation.config_checks)
        check_positive_int("LearnedSourceConfig.max_points_per_pad", self.max_points_per_pad)
        check_choice("LearnedSourceConfig.marker_field", self.marker_field, MARKER_FIELDS)

    @property
    def pads(self) -> tuple[GelPadConfig, GelPadConfig]:
        """The (left, right) sensors."""
        return self.pad, self.pad if self.right_pad is None else self.right_pad


def no_contact_image(pad: GelPadConfig | None = None) -> np.ndarray:
    """The (H, W, 3) uint8 image of a pad with nothing touching it (markers at rest).

    The image depends on the sensor only, not on any object: a small box stands in for the
    object the renderer needs. ``pad`` defaults to ``GelPadConfig()``.
    """
    return _no_contact_image(GelPadConfig() if pad is None else pad).copy()


@functools.lru_cache(maxsize=16)
def _no_contact_image(pad: GelPadConfig) -> np.ndarray:
    """:func:`no_contact_image`, rendered once per sensor in a process (read-only)."""
    image = PadRenderer(trimesh.creation.box((0.01, 0.01, 0.01)), pad).background_rgb("left")
    image.flags.writeable = False
    return image


@functools.lru_cache(maxsize=4)
def _load(folder: Path) -> TactileModels:
    """The models in ``folder``, loaded once per process.

    An evaluation builds a source per episode; they all share these models, which nothing
    modifies.
    """
    return TactileModels.load(folder)


class LearnedTactileSource:
    """The tactile models as a tactile source (see the module docstring).

    Args:
        config: Which weights, how many points, the pads.
        models: Already loaded models (then ``config.weights`` is ignored), e.g. to share
            one copy between sources.
        rest_rgb: The (left, right) sensors' own (H, W, 3) uint8 rest images, e.g. a real
            sensor's or a recording's; None: rendered from ``config``'s pads.

    Raises:
        TypeError: If ``config`` is not a :class:`LearnedSourceConfig`.
        estimation.tactile.models.TactileWeightsError: If a weights file is missing,
            truncated or does not fit; the message says how to regenerate it.
    """

    name = "learned"

    def __init__(
        self,
        config: LearnedSourceConfig = LearnedSourceConfig(),
        models: TactileModels | None = None,
        rest_rgb: tuple[np.ndarray, np.ndarray] | None = None,
    ):
        if not isinstance(config, LearnedSourceConfig):
            raise TypeError(f"config must be a LearnedSourceConfig, got {type(config).__name__}")
        self.config = config
        if models is None:
            folder = WEIGHTS_DIR if config.weights is None else Path(config.weights)
            models = _load(folder.resolve())
        self.models = models
        left, right = config.pads
        if rest_rgb is None:
            self._backgrounds = (_no_contact_image(left), _no_contact_image(right))
        else:
            images = tuple(np.asarray(image) for image in rest_rgb)
            shape = (*left.resolution_px, 3)
            if len(images) != 2 or any(i.shape != shape or i.dtype != np.uint8 for i in images):
                raise ValueError(f"rest_rgb must be two {shape} uint8 images, one a pad")
            self._backgrounds = (images[0], images[1])
        self._trackers: tuple[MarkerTracker, ...] = ()
        if config.marker_field == "tracked":
            trackers = []
            for pad, background in zip(config.pads, self._backgrounds, strict=True):
                settings = config.tracker or MarkerTrackerConfig.for_pad(pad.marker_radius_px)
                rest = rest_markers(background, pad.marker_grid, settings)
                trackers.append(MarkerTracker(rest, pad.marker_grid, settings))
            self._trackers = tuple(trackers)

    @property
    def rest_rgb(self) -> tuple[np.ndarray, np.ndarray]:
        """The (left, right) (H, W, 3) uint8 rest images the models and trackers use."""
        return self._backgrounds

    @property
    def trackers(self) -> tuple[MarkerTracker, ...]:
        """The (left, right) pads' marker trackers; empty for the renderer's fields."""
        return self._trackers

    def marker_fields(self, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
        """The (left, right) (M, 2) px marker fields the models read for ``frame``."""
        pads = (frame.left, frame.right)
        if not self._trackers:
            return pads[0].marker_shift_px, pads[1].marker_shift_px
        left, right = (
            tracker.track((*pad.stream_rgb, pad.rgb)).shift_px
            for tracker, pad in zip(self._trackers, pads, strict=True)
        )
        return left, right

    def predict(self, frame: Frame) -> TactilePrediction:
        """The models' raw outputs for one frame (no t = 0 convention)."""
        return self.models.predict(
            (frame.left.rgb, frame.right.rgb),
            self._backgrounds,
            self.marker_fields(frame),
            frame.gripper_gap_m,
        )

    def points(self, frame: Frame, prediction: TactilePrediction) -> list[np.ndarray]:
        """Each pad's (N, 3) m predicted contact points, gripper frame, all of them."""
        geometry = self.models.geometry
        pads = (frame.left, frame.right)
        return [
            deproject(prediction.depth_m[i], pad.gripper_T_pad, geometry)
            for i, pad in enumerate(pads)
        ]

    def observe(self, frame: Frame, rng: np.random.Generator) -> Observation:
        """The estimator's inputs for one frame.

        Args:
            frame: A frame from :class:`~tacgraph_gym.sim.world.TactileWorld`.
            rng: Draws the points' subsample (the only randomness).
        """
        check_generator("rng", rng)
        check_frame(frame)
        prediction = self.predict(frame)
        if frame.t == 0:
            in_hand_T, grasp_wrench, in_contact = np.eye(4), np.zeros(6), False
        else:
            in_hand_T = pose_from_rotvec(prediction.in_hand[3:], prediction.in_hand[:3])
            grasp_wrench, in_contact = prediction.grasp_wrench, prediction.in_contact
        points = []
        for pad_points in self.points(frame, prediction):
            points.append(subsample_rows(pad_points, self.config.max_points_per_pad, rng))
        return frame_observation(frame, points, in_hand_T, grasp_wrench, in_contact)
