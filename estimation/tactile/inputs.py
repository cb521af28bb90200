"""The tactile models' inputs: the pad they were trained for and the arrays they see.

Arrays in, arrays out, no torch and no simulator: :class:`PadGeometry` (the pad, which travels
with the weights so that a caller with another pad gets a clear error rather than silent
nonsense), the average pooling that keeps inference within a few ms, the depth model's input
(:func:`depth_inputs`), the marker models' inputs (:func:`marker_inputs`), and the
de-projection of a depth map into the tactile point cloud ``P^T`` (:func:`deproject`).

Frames: the pad frame and the gripper frame are those of ``tacgraph_gym.tactile.pad`` (pad x
along image columns = gripper +z on both pads; pad y along image rows = gripper +x on the left
pad and -x on the right one; pad z into the gel's far side).

Why the marker inputs are arranged as they are: a point ``p`` of the grasped object moves by
``t + ω × p`` under a small displacement. On the two pads, at gripper ``y = ∓(gap/2 + depth)``
(pressed into the gels), the in-plane motions' mean carries ``t_x, t_z`` and the twist
``ω_y``, and their difference divided by the lever ``gap + depth_left + depth_right`` (the
object's width there) is ``ω_x`` and ``-ω_z`` exactly, whatever the object's width. Giving
the network that quotient, rather than the raw fields and the gap, is what lets a model
trained on 17-42 mm wide grasps work on a 6 mm thin wrench. ``t_y`` (along the closing axis)
moves no marker; it shows as one pad pressed deeper than the other, hence the depth inputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from estimation.tactile.plain import from_plain

__all__ = [
    "DEG_PER_RAD",
    "DEPTH_SCALE",
    "MARKER_CHANNELS",
    "MARKER_GLOBALS",
    "PadGeometry",
    "deproject",
    "depth_at_markers",
    "depth_inputs",
    "depth_inputs_last",
    "marker_inputs",
    "pool_depth",
    "pool_rgb",
    "printed_grid_px",
]

#: The image difference is divided by this many uint8 levels before the depth model.
DEPTH_SCALE = 16.0
#: Channels of the marker grid that :func:`marker_inputs` returns.
MARKER_CHANNELS = 10
#: Global inputs beside the grid (the pads' deepest indentations and their difference).
MARKER_GLOBALS = 3
#: The marker inputs' angles, and the displacement model's rotation, are in degrees.
DEG_PER_RAD = 180.0 / math.pi


def printed_grid_px(
    resolution_px: tuple[int, int], marker_grid: tuple[int, int], spacing_scale: float = 1.0
) -> np.ndarray:
    """(M, 2) centres (u, v), px, of an evenly printed marker grid, row-major.

    Args:
        resolution_px: (H, W) of the image.
        marker_grid: (rows, cols) of markers; at a ``spacing_scale`` of 1 they keep a
            half-pitch margin to the image's edges.
        spacing_scale: The pitch relative to that, about the image centre.
    """
    height, width = resolution_px
    rows, cols = marker_grid
    marker_v = (np.arange(rows) + 0.5) * height / rows - 0.5
    marker_u = (np.arange(cols) + 0.5) * width / cols - 0.5
    mu, mv = np.meshgrid(marker_u, marker_v)
    centres_px = np.stack([mu.ravel(), mv.ravel()], axis=1)
    if spacing_scale != 1.0:
        middle_px = np.array([width / 2 - 0.5, height / 2 - 0.5])
        centres_px = middle_px + spacing_scale * (centres_px - middle_px)
    return centres_px


@dataclass(frozen=True)
class PadGeometry:
    """The pad the models were trained for. Lengths in m, pixels at the native resolution.

    Attributes:
        resolution_px: (H, W) of the rendered images.
        size_m: (extent along image rows / pad y, along columns / pad x).
        marker_grid: (rows, cols) of markers, evenly spaced (a half-pitch margin at a spacing
            scale of 1).
        marker_spacing_scale: The grid's pitch relative to that margin's, about the image
            centre (``GelPadConfig.marker_spacing_scale``).
        pool: The models see the images average-pooled by this factor.
        contact_threshold_m: Depth above which a pixel is in contact (the point cloud).
    """

    resolution_px: tuple[int, int] = (120, 160)
    size_m: tuple[float, float] = (0.018, 0.024)
    marker_grid: tuple[int, int] = (7, 9)
    marker_spacing_scale: float = 1.0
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
        return from_plain(cls, plain)

    @property
    def pooled_px(self) -> tuple[int, int]:
        """(h, w) of the pooled images the models see."""
        return (self.resolution_px[0] // self.pool, self.resolution_px[1] // self.pool)

    @property
    def pitch_m(self) -> tuple[float, float]:
        """(along rows, along columns) size of one native pixel, m."""
        return (self.size_m[0] / self.resolution_px[0], self.size_m[1] / self.resolution_px[1])

    def marker_rest_px(self) -> np.ndarray:
        """(M, 2) marker centres (u, v) at rest, native px, row-major (as the renderer's)."""
        return printed_grid_px(self.resolution_px, self.marker_grid, self.marker_spacing_scale)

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


def pool_rgb(rgb: np.ndarray, pool: int) -> np.ndarray:
    """Average-pools (..., H, W, 3) uint8 images by ``pool`` to (..., H/pool, W/pool, 3) uint8."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim < 3 or rgb.shape[-1] != 3:
        raise ValueError(f"rgb must be (..., H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    *lead, height, width, _ = rgb.shape
    if height % pool or width % pool:
        raise ValueError(f"image size {(height, width)} is not a multiple of pool {pool}")
    if pool > 16:  # a block's sum would overflow 16 bits
        blocks = rgb.reshape(*lead, height // pool, pool, width // pool, pool, 3)
        return np.rint(blocks.mean(axis=(-4, -2), dtype=np.float32)).astype(np.uint8)
    # The blocks' exact integer sums, then one float32 division: the float32 mean's values,
    # several times faster than a reduction over the strided block axes.
    total = np.zeros((*lead, height // pool, width // pool, 3), np.uint16)
    for row in range(pool):
        for col in range(pool):
            total += rgb[..., row::pool, col::pool, :]
    return np.rint(total.astype(np.float32) / np.float32(pool * pool)).astype(np.uint8)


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
        background_pooled: (h, w, 3) uint8 pooled no-contact image, or any array that
            broadcasts against ``rgb_pooled`` ((2, h, w, 3): each pad's own; (N, 2, h, w, 3):
            each sample's sensors).

    Returns:
        Channels 0-2: the image minus the no-contact image in units of :data:`DEPTH_SCALE`
        levels; 3-5: the no-contact image, scaled to about [-1, 1].
    """
    last = depth_inputs_last(rgb_pooled, background_pooled)
    return np.ascontiguousarray(np.moveaxis(last, -1, -3))


def depth_inputs_last(rgb_pooled: np.ndarray, background_pooled: np.ndarray) -> np.ndarray:
    """:func:`depth_inputs` with the channels last: (..., h, w, 6) float32, the same values.

    Laid out as oneDNN's channels-last convolutions read them, with no copy between.
    """
    rgb = np.asarray(rgb_pooled, dtype=np.float32)
    background = np.asarray(background_pooled, dtype=np.float32)
    difference = (rgb - background) / DEPTH_SCALE
    light = np.broadcast_to(background / 128.0 - 1.0, difference.shape)
    return np.concatenate([difference, light], axis=-1)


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
    to_deg = DEG_PER_RAD / lever_mm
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
