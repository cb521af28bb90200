"""The paper's object-agnostic tactile models (section IV-A), in torch.

Three small convolutional models turn the two pads' raw readings into the estimator's inputs:

- :class:`DepthUNet`: one pad's RGB image minus its no-contact image -> the gel's indentation
  depth map (the paper's U-Net, trained on the difference image, which it found works better
  than the raw image). The no-contact image rides along as three more channels: a flat press
  only dims the image, by a fraction of each LED's local light, and the net needs that light
  to turn the dimming into a depth. Thresholded and de-projected, it gives the tactile point
  cloud ``P^T``.
- :class:`MarkerNet` as the *displacement* model: both pads' marker fields -> the in-hand
  displacement ``δ_t`` as ``[t (mm), rotation vector (deg)]``, gripper frame.
- :class:`MarkerNet` as the *wrench* model: the same inputs -> the grasp wrench ``w_t`` as
  ``[force (N), torque about the gripper origin (N·mm)]``, gripper frame. The contact flag
  ``b_t`` is its force norm above a threshold (the paper's ``||w_t|| > ε``).

Everything here is arrays in, arrays out: no simulator. The pad geometry the models were
trained for travels with their weights (:class:`PadGeometry`), and a caller with another pad
gets a clear error rather than silent nonsense.

Frames: the pad frame and the gripper frame are those of ``tacgraph_gym.tactile.pad`` (pad x along
image columns = gripper +z on both pads; pad y along image rows = gripper +x on the left pad
and -x on the right one; pad z into the gel's far side). Images are average-pooled by
``PadGeometry.pool`` before the models see them, which keeps inference within a few ms.

Why the marker inputs are arranged as they are (:func:`marker_inputs`): a point ``p`` of the
grasped object moves by ``t + ω × p`` under a small displacement. On the two pads, at gripper
``y = ∓(gap/2 + depth)`` (pressed into the gels), the in-plane motions' mean carries ``t_x,
t_z`` and the twist ``ω_y``, and their difference divided by the lever ``gap + depth_left +
depth_right`` (the object's width there) is
``ω_x`` and ``-ω_z`` exactly, whatever the object's width. Giving the network that quotient,
rather than the raw fields and the gap, is what lets a model trained on 17-42 mm wide grasps
work on a 6 mm thin wrench. ``t_y`` (along the closing axis) moves no marker; it shows as
one pad pressed deeper than the other, hence the depth inputs.
"""

from __future__ import annotations

import math
import zipfile
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from estimation.cache import atomic_write
from estimation.tactile import WEIGHT_FILES, WEIGHTS_DIR

__all__ = [
    "CONTACT_THRESHOLD_N",
    "DEPTH_SCALE",
    "WEIGHTS_DIR",
    "DepthUNet",
    "MarkerNet",
    "MarkerNetConfig",
    "DepthUNetConfig",
    "PadGeometry",
    "TactileModels",
    "TactilePrediction",
    "TactileWeightsError",
    "deproject",
    "depth_at_markers",
    "depth_inputs",
    "load_model",
    "marker_inputs",
    "pool_depth",
    "pool_rgb",
    "save_model",
]

#: Bumped whenever the saved layout changes; an older file is then a clear error.
FORMAT_VERSION = 2
#: The image difference is divided by this many uint8 levels before the depth model.
DEPTH_SCALE = 16.0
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
_MARKER_CHANNELS = 10
_MARKER_GLOBALS = 3
_RAD_TO_DEG = 180.0 / math.pi


class TactileWeightsError(RuntimeError):
    """A weights file is missing, unreadable, or does not fit the model that loads it."""


@dataclass(frozen=True)
class PadGeometry:
    """The pad the models were trained for. Lengths in m, pixels at the native resolution.

    Attributes:
        resolution_px: (H, W) of the rendered images.
        size_m: (extent along image rows / pad y, along columns / pad x).
        marker_grid: (rows, cols) of markers, evenly spaced with a half-pitch margin.
        pool: The models see the images average-pooled by this factor.
        contact_threshold_m: Depth above which a pixel is in contact (the point cloud).
    """

    resolution_px: tuple[int, int] = (120, 160)
    size_m: tuple[float, float] = (0.018, 0.024)
    marker_grid: tuple[int, int] = (7, 9)
    pool: int = 2
    contact_threshold_m: float = 5e-5

    def __post_init__(self):
        height, width = self.resolution_px
        if self.pool < 1 or height % self.pool or width % self.pool:
            raise ValueError(
                f"PadGeometry.pool must be a positive divisor of {self.resolution_px}, "
                f"got {self.pool}"
            )

    @classmethod
    def from_plain(cls, plain: dict[str, Any]) -> PadGeometry:
        """The geometry from its JSON form (lists for tuples), as model and data files hold it.

        Raises:
            ValueError: For a field the class does not have.
        """
        return _from_plain(cls, plain)

    @property
    def pooled_px(self) -> tuple[int, int]:
        """(h, w) of the pooled images the models see."""
        return (self.resolution_px[0] // self.pool, self.resolution_px[1] // self.pool)

    @property
    def pooled_pitch_m(self) -> tuple[float, float]:
        """(along rows, along columns) size of one pooled pixel, m."""
        h, w = self.pooled_px
        return (self.size_m[0] / h, self.size_m[1] / w)

    @property
    def pitch_m(self) -> tuple[float, float]:
        """(along rows, along columns) size of one native pixel, m."""
        return (self.size_m[0] / self.resolution_px[0], self.size_m[1] / self.resolution_px[1])

    def marker_rest_px(self) -> np.ndarray:
        """(M, 2) marker centres (u, v) at rest, native px, row-major (as the renderer's)."""
        height, width = self.resolution_px
        rows, cols = self.marker_grid
        marker_v = (np.arange(rows) + 0.5) * height / rows - 0.5
        marker_u = (np.arange(cols) + 0.5) * width / cols - 0.5
        mu, mv = np.meshgrid(marker_u, marker_v)
        return np.stack([mu.ravel(), mv.ravel()], axis=1)

    def marker_index(self, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols), (M,) each, of the pixel under each marker's rest centre.

        Args:
            shape: (h, w) of an image that pools the native one by a whole factor.

        Raises:
            ValueError: If ``shape`` does not pool the native resolution evenly.
        """
        uv = self.marker_rest_px()
        h, w = shape
        factor = self.resolution_px[0] // h
        if h * factor != self.resolution_px[0] or w * factor != self.resolution_px[1]:
            raise ValueError(f"{shape} does not pool the {self.resolution_px} pad evenly")
        rows = np.clip(np.floor((uv[:, 1] + 0.5) / factor).astype(int), 0, h - 1)
        cols = np.clip(np.floor((uv[:, 0] + 0.5) / factor).astype(int), 0, w - 1)
        return rows, cols

    @property
    def depth_px(self) -> tuple[int, int]:
        """(h, w) of the depth model's output: half the pooled input's."""
        h, w = self.pooled_px
        return (h // 2, w // 2)


# --------------------------------------------------------------------------------- inputs
def pool_rgb(rgb: np.ndarray, pool: int) -> np.ndarray:
    """Average-pools (..., H, W, 3) uint8 images by ``pool`` to (..., H/pool, W/pool, 3) uint8."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim < 3 or rgb.shape[-1] != 3:
        raise ValueError(f"rgb must be (..., H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    *lead, height, width, _ = rgb.shape
    if height % pool or width % pool:
        raise ValueError(f"image size {(height, width)} is not a multiple of pool {pool}")
    blocks = rgb.reshape(*lead, height // pool, pool, width // pool, pool, 3)
    return np.rint(blocks.mean(axis=(-4, -2), dtype=np.float32)).astype(np.uint8)


def pool_depth(depth_m: np.ndarray, pool: int) -> np.ndarray:
    """Average-pools (..., H, W) depth maps (m) by ``pool``; float32, m."""
    depth_m = np.asarray(depth_m, dtype=np.float32)
    *lead, height, width = depth_m.shape
    if height % pool or width % pool:
        raise ValueError(f"depth size {(height, width)} is not a multiple of pool {pool}")
    return depth_m.reshape(*lead, height // pool, pool, width // pool, pool).mean(axis=(-3, -1))


def depth_inputs(rgb_pooled: np.ndarray, background_pooled: np.ndarray) -> np.ndarray:
    """The depth model's input, channels first: (..., 6, h, w) float32.

    Args:
        rgb_pooled: (..., h, w, 3) uint8 pooled tactile images.
        background_pooled: (h, w, 3) uint8 pooled no-contact image.

    Returns:
        Channels 0-2: the image minus the no-contact image in units of :data:`DEPTH_SCALE`
        levels; 3-5: the no-contact image, scaled to about [-1, 1].
    """
    rgb = np.asarray(rgb_pooled, dtype=np.float32)
    background = np.asarray(background_pooled, dtype=np.float32)
    difference = np.moveaxis((rgb - background) / DEPTH_SCALE, -1, -3)
    light = np.broadcast_to(np.moveaxis(background / 128.0 - 1.0, -1, -3), difference.shape)
    return np.concatenate([difference, light], axis=-3)


def depth_at_markers(depth_mm: np.ndarray, geometry: PadGeometry) -> np.ndarray:
    """Depth maps sampled under each marker's rest centre: (..., M) mm.

    Args:
        depth_mm: (..., h, w) depth maps, mm, at any resolution that divides the native one.
        geometry: The pad.
    """
    depth_mm = np.asarray(depth_mm)
    rows, cols = geometry.marker_index(depth_mm.shape[-2:])
    return depth_mm[..., rows, cols]


def marker_inputs(
    marker_shift_px: np.ndarray,
    marker_depth_mm: np.ndarray,
    max_depth_mm: np.ndarray,
    gap_m: np.ndarray,
    geometry: PadGeometry,
) -> tuple[np.ndarray, np.ndarray]:
    """The marker models' inputs for N pad pairs (see the module docstring for why).

    Args:
        marker_shift_px: (N, 2, M, 2) (du, dv) marker displacement of the (left, right) pads,
            native px.
        marker_depth_mm: (N, 2, M) indentation under each marker, mm.
        max_depth_mm: (N, 2) deepest indentation of each pad, mm.
        gap_m: (N,) distance between the undeformed gels, m.
        geometry: The pad.

    Returns:
        (grid, globals): (N, 10, rows, cols) float32 per-marker channels on a grid whose rows
        run along gripper +x and columns along gripper +z (mean in-plane motion x, z in mm;
        the pads' motion difference over the lever for ω_x and -ω_z in deg; depth left,
        right in mm; contact left, right; the marker's gripper x, z in cm), and (N, 3)
        float32 [max depth left mm, max depth right mm, their difference].
    """
    shift = np.asarray(marker_shift_px, dtype=np.float64)
    depth = np.asarray(marker_depth_mm, dtype=np.float64)
    count = shift.shape[0]
    rows, cols = geometry.marker_grid
    if shift.shape != (count, 2, rows * cols, 2) or depth.shape != (count, 2, rows * cols):
        raise ValueError(
            f"marker fields must be (N, 2, {rows * cols}, 2) px and depths (N, 2, "
            f"{rows * cols}) mm, got {shift.shape} and {depth.shape}"
        )
    pitch_row_mm, pitch_col_mm = (1e3 * p for p in geometry.pitch_m)
    pad_x_mm = shift[..., 0] * pitch_col_mm  # along columns = gripper z on both pads
    pad_y_mm = shift[..., 1] * pitch_row_mm  # along rows = gripper +x (left), -x (right)
    gripper_x = np.stack([pad_y_mm[:, 0], -pad_y_mm[:, 1]], axis=1).reshape(count, 2, rows, cols)
    gripper_z = pad_x_mm.reshape(count, 2, rows, cols)
    depth = depth.reshape(count, 2, rows, cols)
    # The right pad's rows run along gripper -x: flip them onto the left pad's.
    gripper_x[:, 1] = gripper_x[:, 1, ::-1]
    gripper_z[:, 1] = gripper_z[:, 1, ::-1]
    depth[:, 1] = depth[:, 1, ::-1]
    gap_mm = 1e3 * np.asarray(gap_m, dtype=np.float64).reshape(count, 1, 1)
    # The object's surface under a marker is pressed ``depth`` *into* the gel, beyond the
    # undeformed surface at y = -+gap/2: the two touched points are gap + both depths apart.
    lever_mm = np.maximum(gap_mm + depth[:, 0] + depth[:, 1], 0.5)
    to_deg = _RAD_TO_DEG / lever_mm
    uv = geometry.marker_rest_px()
    pad_pos_x_mm = 1e3 * (uv[:, 0] + 0.5 - geometry.resolution_px[1] / 2) * geometry.pitch_m[1]
    pad_pos_y_mm = 1e3 * (uv[:, 1] + 0.5 - geometry.resolution_px[0] / 2) * geometry.pitch_m[0]
    position_x = np.broadcast_to(pad_pos_y_mm.reshape(rows, cols) / 10.0, (count, rows, cols))
    position_z = np.broadcast_to(pad_pos_x_mm.reshape(rows, cols) / 10.0, (count, rows, cols))
    contact = (depth > 1e3 * geometry.contact_threshold_m).astype(np.float64)
    grid = np.stack(
        [
            gripper_x.mean(axis=1),
            gripper_z.mean(axis=1),
            np.clip((gripper_x[:, 1] - gripper_x[:, 0]) * to_deg, -30.0, 30.0),
            np.clip((gripper_z[:, 1] - gripper_z[:, 0]) * to_deg, -30.0, 30.0),
            depth[:, 0],
            depth[:, 1],
            contact[:, 0],
            contact[:, 1],
            position_x,
            position_z,
        ],
        axis=1,
    )
    max_depth = np.asarray(max_depth_mm, dtype=np.float64).reshape(count, 2)
    # No gap among them: every channel above is already independent of the object's width,
    # and the gap itself would put a thin test object (a 4 mm wrench grasp) far outside the
    # 17-42 mm of the train grasps.
    globals_ = np.column_stack([max_depth, max_depth[:, 1] - max_depth[:, 0]])
    return grid.astype(np.float32), globals_.astype(np.float32)


def deproject(depth_m: np.ndarray, gripper_T_pad: np.ndarray, geometry: PadGeometry) -> np.ndarray:
    """One pad's pooled depth map -> its tactile point cloud, as ``tacgraph_gym.tactile.pad`` does.

    Args:
        depth_m: (h, w) indentation, m, at a resolution that pools the native one evenly.
        gripper_T_pad: (4, 4) the pad's pose in the gripper frame.
        geometry: The pad.

    Returns:
        (N, 3) m, gripper frame: each pixel deeper than ``contact_threshold_m``, at its depth
        below the gel surface along the pad's +z, row-major.
    """
    h, w = depth_m.shape
    geometry.marker_index((h, w))  # checks the resolution
    pitch_row, pitch_col = geometry.size_m[0] / h, geometry.size_m[1] / w
    rows, cols = np.nonzero(depth_m > geometry.contact_threshold_m)
    pad_p = np.column_stack(
        [(cols + 0.5 - w / 2) * pitch_col, (rows + 0.5 - h / 2) * pitch_row, -depth_m[rows, cols]]
    )
    return pad_p @ gripper_T_pad[:3, :3].T + gripper_T_pad[:3, 3]


# --------------------------------------------------------------------------------- models
@dataclass(frozen=True)
class DepthUNetConfig:
    """A three-level U-Net.

    Attributes:
        channels: Channels per level, finest first.
        in_channels: Input channels: those of :func:`depth_inputs`.
    """

    channels: tuple[int, int, int] = (16, 32, 64)
    in_channels: int = 6


def _block(in_channels: int, out_channels: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, 3, padding=1),
        nn.ReLU(inplace=True),
        nn.Conv2d(out_channels, out_channels, 3, padding=1),
        nn.ReLU(inplace=True),
    )


class DepthUNet(nn.Module):
    """:func:`depth_inputs` (B, 6, h, w) -> indentation depth (B, h / 2, w / 2) in mm.

    h and w must be even. The output is at half the input's resolution (each output
    pixel the mean depth of a 2 x 2 input block; see :func:`pool_depth`) and not clipped;
    callers clip it at 0.
    """

    def __init__(self, config: DepthUNetConfig = DepthUNetConfig()):
        super().__init__()
        c0, c1, c2 = config.channels
        self.config = config
        # A stride-2 first layer: it still sees every input pixel, and the rest of the net
        # runs on a quarter of them (inference for both pads within a few ms on one core).
        self.enc0 = nn.Sequential(
            nn.Conv2d(config.in_channels, c0, 3, stride=2, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(c0, c0, 3, padding=1),
            nn.ReLU(inplace=True),
        )
        self.enc1 = _block(c0, c1)
        self.enc2 = _block(c1, c2)
        self.up1 = nn.Conv2d(c2, c1, 1)
        self.dec1 = _block(2 * c1, c1)
        self.up0 = nn.Conv2d(c1, c0, 1)
        self.dec0 = _block(2 * c0, c0)
        self.head = nn.Conv2d(c0, 1, 1)

    @staticmethod
    def _up(features: torch.Tensor, like: torch.Tensor, project: nn.Module) -> torch.Tensor:
        """Nearest upsampling to ``like``'s size (odd sizes too), then a 1 x 1 projection."""
        return project(nn.functional.interpolate(features, size=like.shape[-2:], mode="nearest"))

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        """(B, 6, h, w) inputs -> (B, h / 2, w / 2) depth, mm."""
        e0 = self.enc0(inputs)
        e1 = self.enc1(nn.functional.max_pool2d(e0, 2))
        e2 = self.enc2(nn.functional.max_pool2d(e1, 2))
        d1 = self.dec1(torch.cat([self._up(e2, e1, self.up1), e1], dim=1))
        d0 = self.dec0(torch.cat([self._up(d1, e0, self.up0), e0], dim=1))
        return self.head(d0)[:, 0]


@dataclass(frozen=True)
class MarkerNetConfig:
    """A small CNN on the (10, rows, cols) marker grid, then an MLP with the global inputs.

    Attributes:
        grid: (rows, cols) of the marker grid.
        conv_channels: Channels of the two 3x3 convolutions.
        hidden: Width of the two hidden MLP layers.
    """

    grid: tuple[int, int] = (7, 9)
    conv_channels: int = 32
    hidden: int = 128


class MarkerNet(nn.Module):
    """Marker inputs -> a 6-vector in physical units (see the module docstring).

    The targets' mean and standard deviation are buffers: the network regresses normalised
    targets and :meth:`forward` returns physical ones.
    """

    target_mean: torch.Tensor
    target_std: torch.Tensor

    def __init__(self, config: MarkerNetConfig = MarkerNetConfig()):
        super().__init__()
        self.config = config
        c = config.conv_channels
        rows, cols = config.grid
        self.conv = nn.Sequential(
            nn.Conv2d(_MARKER_CHANNELS, c, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(c, c, 3, padding=1),
            nn.ReLU(inplace=True),
        )
        self.mlp = nn.Sequential(
            nn.Linear(c * rows * cols + _MARKER_GLOBALS, config.hidden),
            nn.ReLU(inplace=True),
            nn.Linear(config.hidden, config.hidden),
            nn.ReLU(inplace=True),
            nn.Linear(config.hidden, 6),
        )
        self.register_buffer("target_mean", torch.zeros(6))
        self.register_buffer("target_std", torch.ones(6))

    def normalised(self, grid: torch.Tensor, globals_: torch.Tensor) -> torch.Tensor:
        """(B, 6) prediction in normalised units (what training regresses)."""
        features = self.conv(grid).flatten(1)
        return self.mlp(torch.cat([features, globals_], dim=1))

    def forward(self, grid: torch.Tensor, globals_: torch.Tensor) -> torch.Tensor:
        """(B, 6) prediction in physical units."""
        return self.normalised(grid, globals_) * self.target_std + self.target_mean


# --------------------------------------------------------------------------------- weights
_MODEL_CLASSES = {
    "depth": (DepthUNet, DepthUNetConfig),
    "displacement": (MarkerNet, MarkerNetConfig),
    "wrench": (MarkerNet, MarkerNetConfig),
}


def _config_to_plain(config: Any) -> dict[str, Any]:
    """A dataclass as JSON-ready values (tuples as lists)."""
    return {
        key: list(value) if isinstance(value, tuple) else value
        for key, value in asdict(config).items()
    }


def save_model(path: Path, kind: str, model: nn.Module, geometry: PadGeometry, meta: dict) -> None:
    """Writes one model file (atomically): its kind, config, pad geometry, weights, ``meta``.

    ``meta`` must hold only plain values (numbers, strings, lists, dicts) so the file loads
    with ``weights_only=True``.
    """
    payload = {
        "format": FORMAT_VERSION,
        "kind": kind,
        "config": _config_to_plain(model.config),
        "geometry": _config_to_plain(geometry),
        "state_dict": {key: value.detach().cpu() for key, value in model.state_dict().items()},
        "meta": meta,
    }
    atomic_write(Path(path), lambda handle: torch.save(payload, handle))


def _from_plain(cls: Any, plain: dict[str, Any]) -> Any:
    """A dataclass ``cls`` from its JSON form (lists back to tuples)."""
    unknown = set(plain) - {item.name for item in fields(cls)}
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields {sorted(unknown)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in plain.items()})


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
        model = model_class(_from_plain(config_class, payload["config"]))
        model.load_state_dict(payload["state_dict"], strict=True)
        geometry = _from_plain(PadGeometry, payload["geometry"])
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
            background_pooled: (h, w, 3) uint8 pooled no-contact image.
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
        inputs = depth_inputs(rgb_pooled, background_pooled).reshape(count * 2, -1, h, w)
        depth_mm = self.depth(torch.from_numpy(np.ascontiguousarray(inputs))).clamp_min(0.0).numpy()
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
        in_hand = np.concatenate([1e-3 * displacement[:, :3], displacement[:, 3:] / _RAD_TO_DEG], 1)
        wrench = np.concatenate([wrench[:, :3], 1e-3 * wrench[:, 3:]], axis=1)
        return 1e-3 * depth_mm.astype(np.float64), in_hand, wrench

    def predict(
        self,
        rgb: tuple[np.ndarray, np.ndarray],
        background_rgb: np.ndarray,
        marker_shift_px: tuple[np.ndarray, np.ndarray],
        gap_m: float,
    ) -> TactilePrediction:
        """Runs the models on one pad pair at the native resolution.

        Args:
            rgb: The (left, right) (H, W, 3) uint8 images.
            background_rgb: (H, W, 3) uint8 no-contact image of the pad.
            marker_shift_px: The (left, right) (M, 2) marker fields, native px.
            gap_m: Distance between the undeformed gels, m.
        """
        pool = self.geometry.pool
        expected = (*self.geometry.resolution_px, 3)
        for image in (*rgb, background_rgb):
            if np.shape(image) != expected:
                raise ValueError(
                    f"the tactile models were trained on {expected} images, got "
                    f"{np.shape(image)}; use a pad with resolution {self.geometry.resolution_px}"
                )
        depth_m, in_hand, wrench = self.predict_batch(
            pool_rgb(np.stack(rgb), pool)[None],
            pool_rgb(background_rgb, pool),
            np.stack(marker_shift_px)[None],
            np.array([gap_m]),
        )
        in_contact = bool(np.linalg.norm(wrench[0, :3]) > self.contact_threshold_n)
        return TactilePrediction(depth_m[0], in_hand[0], wrench[0], in_contact)
