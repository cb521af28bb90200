"""The three tactile models together: their weight files, and the pipeline that runs them.

The networks (:mod:`estimation.tactile.networks`) turn the two pads' raw readings into the
estimator's inputs: the tactile point cloud ``P^T``, the in-hand displacement ``δ_t``, the
grasp wrench ``w_t`` and the contact flag ``b_t``. This module holds

- the weight files: one per model, a format version, the network's config, the pad geometry
  it was trained for and its weights, written atomically and read with
  ``torch.load(..., weights_only=True)``; a missing, truncated or mismatched file is a
  :class:`TactileWeightsError` that names the file and the command that regenerates it;
- :class:`TactileModels`: the three loaded together, and :meth:`TactileModels.predict`, which
  pools a pad pair's images, makes the inputs (:mod:`estimation.tactile.inputs`), runs the
  three networks and returns SI units.
"""

from __future__ import annotations

import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from estimation.cache import atomic_write
from estimation.tactile import WEIGHT_FILES, WEIGHTS_DIR
from estimation.tactile.inputs import (
    DEG_PER_RAD,
    PadGeometry,
    depth_at_markers,
    depth_inputs_last,
    marker_inputs,
    pool_rgb,
)
from estimation.tactile.networks import DepthUNet, DepthUNetConfig, MarkerNet, MarkerNetConfig
from estimation.tactile.plain import from_plain, to_plain

__all__ = [
    "CONTACT_THRESHOLD_N",
    "TactileModels",
    "TactilePrediction",
    "TactileWeightsError",
    "load_model",
    "save_model",
]

#: Bumped whenever the saved layout changes; an older file is then a clear error.
FORMAT_VERSION = 2
#: The command that regenerates the shipped weights, quoted by every loading error.
REGENERATE = (
    "tacgraph make-tactile-data --samples 16000 --out data/tactile --seed 0 && "
    "tacgraph make-tactile-data --samples 6000 --pokes-per-grasp 0 --deltas-per-grasp 4 "
    "--end-in-pad 0.75 --out data/tactile_ends --seed 1 && "
    "tacgraph train-tactile --data data/tactile,data/tactile_ends "
    "--out estimation/tactile/weights --depth-epochs 10"
)
#: Contact when the predicted force's norm exceeds this, N; training stores it with the wrench
#: model, and :meth:`TactileModels.load` reads it from there.
CONTACT_THRESHOLD_N = 0.5


class TactileWeightsError(RuntimeError):
    """A weights file is missing, unreadable, or does not fit the model that loads it."""


_MODEL_CLASSES = {
    "depth": (DepthUNet, DepthUNetConfig),
    "displacement": (MarkerNet, MarkerNetConfig),
    "wrench": (MarkerNet, MarkerNetConfig),
}


def save_model(path: Path, kind: str, model: nn.Module, geometry: PadGeometry, meta: dict) -> None:
    """Writes one model file (atomically): its kind, config, pad geometry, weights, ``meta``.

    ``meta`` must hold only plain values (numbers, strings, lists, dicts) so the file loads
    with ``weights_only=True``.
    """
    payload = {
        "format": FORMAT_VERSION,
        "kind": kind,
        "config": to_plain(model.config),
        "geometry": to_plain(geometry),
        "state_dict": {key: value.detach().cpu() for key, value in model.state_dict().items()},
        "meta": meta,
    }
    atomic_write(Path(path), lambda handle: torch.save(payload, handle))


def load_model(path: Path, kind: str) -> tuple[nn.Module, PadGeometry, dict]:
    """Loads one model file written by :func:`save_model`, in eval mode.

    Args:
        path: The ``.pt`` file.
        kind: "depth", "displacement" or "wrench": what the file must hold.

    Returns:
        (model, the pad geometry it was trained for, its meta dict).

    Raises:
        TactileWeightsError: If the file is missing, truncated or not a torch file, holds
            another kind of model or format, or its weights do not fit the architecture; the
            message names the file and the command that regenerates it.
    """
    path = Path(path)
    if kind not in _MODEL_CLASSES:
        raise ValueError(f"kind must be one of {sorted(_MODEL_CLASSES)}, got {kind!r}")
    hint = f"regenerate the tactile weights with: {REGENERATE}"
    if not path.is_file():
        raise TactileWeightsError(f"tactile {kind} weights not found: {path}; {hint}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile) as error:
        raise TactileWeightsError(
            f"tactile {kind} weights {path} are unreadable (truncated or not a torch file: "
            f"{error}); {hint}"
        ) from error
    except Exception as error:  # noqa: BLE001 - unpickling a corrupt file can raise anything
        raise TactileWeightsError(
            f"tactile {kind} weights {path} are unreadable ({type(error).__name__}: {error}); "
            f"{hint}"
        ) from error
    if not isinstance(payload, dict) or payload.get("format") != FORMAT_VERSION:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise TactileWeightsError(
            f"tactile {kind} weights {path} have format {found!r}, expected {FORMAT_VERSION}; "
            f"{hint}"
        )
    if payload.get("kind") != kind:
        raise TactileWeightsError(
            f"{path} holds a {payload.get('kind')!r} model, not the {kind} model; {hint}"
        )
    model_class, config_class = _MODEL_CLASSES[kind]
    try:
        model = model_class(from_plain(config_class, payload["config"]))
        model.load_state_dict(payload["state_dict"], strict=True)
        geometry = PadGeometry.from_plain(payload["geometry"])
    except (KeyError, TypeError, ValueError, RuntimeError) as error:
        raise TactileWeightsError(
            f"tactile {kind} weights {path} do not match the {model_class.__name__} "
            f"architecture ({error}); {hint}"
        ) from error
    model.eval()
    return model, geometry, dict(payload.get("meta", {}))


class TactilePrediction(NamedTuple):
    """The models' outputs for one pad pair.

    Attributes:
        depth_m: (2, h, w) indentation of the (left, right) pads at the depth model's
            resolution (``PadGeometry.depth_px``), m, >= 0.
        in_hand: (6,) in-hand displacement ``[t (m), rotation vector (rad)]``, gripper frame.
        grasp_wrench: (6,) ``[force (N), torque (N·m)]`` about the gripper origin, gripper
            frame.
        in_contact: The force's norm is above the contact threshold.
    """

    depth_m: np.ndarray
    in_hand: np.ndarray
    grasp_wrench: np.ndarray
    in_contact: bool


@dataclass
class TactileModels:
    """The three models together, and the pipeline that runs them on one pad pair.

    Attributes:
        depth: The depth model.
        displacement: The displacement model.
        wrench: The wrench model.
        geometry: The pad they were trained for.
        contact_threshold_n: Contact when the predicted force's norm exceeds this, N.
    """

    depth: DepthUNet
    displacement: MarkerNet
    wrench: MarkerNet
    geometry: PadGeometry = field(default_factory=PadGeometry)
    contact_threshold_n: float = CONTACT_THRESHOLD_N
    _frozen_depth: tuple[tuple[tuple[int, int], ...], torch.jit.ScriptModule] | None = field(
        default=None, init=False, repr=False, compare=False
    )

    def _inference_depth(self) -> nn.Module:
        """The depth model, traced and frozen for inference where it is in eval mode.

        A frozen graph runs the same convolutions (to 1e-6 mm) about a third faster on one
        core. It is rebuilt whenever the weights change (a fine-tuning step, a new state dict).
        """
        if self.depth.training:
            return self.depth
        weights = tuple((p.data_ptr(), p._version) for p in self.depth.parameters())
        if self._frozen_depth is None or self._frozen_depth[0] != weights:
            h, w = self.geometry.pooled_px
            example = torch.zeros(2, 6, h, w).contiguous(memory_format=torch.channels_last)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the tracer's notes on shapes as constants
                frozen = torch.jit.freeze(torch.jit.trace(self.depth, example))
            self._frozen_depth = (weights, frozen)
        return self._frozen_depth[1]

    @classmethod
    def load(cls, folder: Path = WEIGHTS_DIR) -> TactileModels:
        """Loads the three model files from ``folder`` (default: the shipped weights).

        The contact threshold is the one stored with the wrench model.

        Raises:
            TactileWeightsError: See :func:`load_model`; also if the three disagree on the pad.
        """
        folder = Path(folder)
        loaded = {kind: load_model(folder / name, kind) for kind, name in WEIGHT_FILES.items()}
        geometries = {geometry for _, geometry, _ in loaded.values()}
        if len(geometries) != 1:
            raise TactileWeightsError(
                f"the tactile models in {folder} were trained for different pads "
                f"{sorted(map(str, geometries))}; regenerate them with: {REGENERATE}"
            )
        depth, displacement, wrench = (
            loaded[kind][0] for kind in ("depth", "displacement", "wrench")
        )
        # load_model builds each kind's own class (_MODEL_CLASSES).
        assert isinstance(depth, DepthUNet)
        assert isinstance(displacement, MarkerNet) and isinstance(wrench, MarkerNet)
        stored = loaded["wrench"][2].get("contact_threshold_n", CONTACT_THRESHOLD_N)
        contact_threshold_n = float(stored)
        return cls(depth, displacement, wrench, geometries.pop(), contact_threshold_n)

    @torch.inference_mode()
    def predict_batch(
        self,
        rgb_pooled: np.ndarray,
        background_pooled: np.ndarray,
        marker_shift_px: np.ndarray,
        gap_m: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Runs all three models on N pad pairs.

        Args:
            rgb_pooled: (N, 2, h, w, 3) uint8 pooled images of the (left, right) pads.
            background_pooled: (h, w, 3) uint8 pooled no-contact image of both pads, or
                (2, h, w, 3) each pad's own.
            marker_shift_px: (N, 2, M, 2) marker fields, native px.
            gap_m: (N,) gel gap, m.

        Returns:
            depth (N, 2, h / 2, w / 2) m (>= 0), in-hand (N, 6) [m, rad], wrench (N, 6)
            [N, N·m].
        """
        h, w = self.geometry.pooled_px
        rgb_pooled = np.asarray(rgb_pooled)
        if rgb_pooled.ndim != 5 or rgb_pooled.shape[1:] != (2, h, w, 3):
            raise ValueError(f"rgb_pooled must be (N, 2, {h}, {w}, 3), got {rgb_pooled.shape}")
        # One thread, always: torch's CPU kernels sum in an order that depends on the thread
        # count, and the evaluation's worker processes must give the serial run's results
        # bit for bit (one thread is also the fastest for these small models).
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return self._predict_batch(rgb_pooled, background_pooled, marker_shift_px, gap_m)
        finally:
            torch.set_num_threads(threads)

    def _predict_batch(self, rgb_pooled, background_pooled, marker_shift_px, gap_m):
        h, w = self.geometry.pooled_px
        count = rgb_pooled.shape[0]
        inputs = depth_inputs_last(rgb_pooled, background_pooled).reshape(count * 2, h, w, -1)
        # Channels last: oneDNN's faster convolutions on one core (the same values to 1e-6 mm);
        # the (B, h, w, 6) array seen as (B, 6, h, w) is already in that layout.
        images = torch.from_numpy(inputs).permute(0, 3, 1, 2)
        depth_mm = self._inference_depth()(images)
        depth_mm = depth_mm.clamp_min(0.0).contiguous().numpy()
        depth_mm = depth_mm.reshape(count, 2, *depth_mm.shape[1:])
        grid, globals_ = marker_inputs(
            marker_shift_px,
            depth_at_markers(depth_mm, self.geometry),
            depth_mm.reshape(count, 2, -1).max(axis=2),
            gap_m,
            self.geometry,
        )
        grid_t, globals_t = torch.from_numpy(grid), torch.from_numpy(globals_)
        displacement = self.displacement(grid_t, globals_t).numpy().astype(np.float64)
        wrench = self.wrench(grid_t, globals_t).numpy().astype(np.float64)
        in_hand = np.concatenate([1e-3 * displacement[:, :3], displacement[:, 3:] / DEG_PER_RAD], 1)
        wrench = np.concatenate([wrench[:, :3], 1e-3 * wrench[:, 3:]], axis=1)
        return 1e-3 * depth_mm.astype(np.float64), in_hand, wrench

    def predict(
        self,
        rgb: tuple[np.ndarray, np.ndarray],
        background_rgb: np.ndarray | tuple[np.ndarray, np.ndarray],
        marker_shift_px: tuple[np.ndarray, np.ndarray],
        gap_m: float,
    ) -> TactilePrediction:
        """Runs the models on one pad pair at the native resolution.

        Args:
            rgb: The (left, right) (H, W, 3) uint8 images.
            background_rgb: (H, W, 3) uint8 no-contact image of both pads, or the (left,
                right) pads' own.
            marker_shift_px: The (left, right) (M, 2) marker fields, native px.
            gap_m: Distance between the undeformed gels, m.
        """
        pool = self.geometry.pool
        expected = (*self.geometry.resolution_px, 3)
        if isinstance(background_rgb, tuple | list):
            backgrounds = tuple(background_rgb)
            if len(backgrounds) != 2:
                raise ValueError(f"give one no-contact image or two, got {len(backgrounds)}")
        else:
            backgrounds = (background_rgb,)
        for image in (*rgb, *backgrounds):
            if np.shape(image) != expected:
                raise ValueError(
                    f"the tactile models were trained on {expected} images, got "
                    f"{np.shape(image)}; use a pad with resolution {self.geometry.resolution_px}"
                )
        depth_m, in_hand, wrench = self.predict_batch(
            pool_rgb(np.stack(rgb), pool)[None],
            pool_rgb(np.stack(backgrounds) if len(backgrounds) == 2 else backgrounds[0], pool),
            np.stack(marker_shift_px)[None],
            np.array([gap_m]),
        )
        in_contact = bool(np.linalg.norm(wrench[0, :3]) > self.contact_threshold_n)
        return TactilePrediction(depth_m[0], in_hand[0], wrench[0], in_contact)
