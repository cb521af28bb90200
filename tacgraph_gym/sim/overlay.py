"""The paper's figure overlay: an estimated object and contact drawn over the true ones.

:meth:`tacgraph_gym.sim.world.TactileWorld.render_scene` renders the scene twice (the true
object, then a copy of it at the estimated pose with the true one moved away: TinyRenderer
has no transparency, and coincident surfaces would z-fight) and :func:`compose` blends the
two into one image here, in the paper's colours.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from scipy.ndimage import binary_dilation, binary_erosion

__all__ = [
    "ESTIMATE_CONTACT_RGB",
    "ESTIMATE_RGB",
    "TRUTH_CONTACT_RGB",
    "TRUTH_RGB",
    "CameraView",
    "compose",
    "project",
    "rgba",
]

#: The paper's figure colours (RGB, 0-255): predicted pose yellow-olive, true pose green,
#: predicted contact purple, true contact red.
ESTIMATE_RGB = (184, 183, 89)
TRUTH_RGB = (83, 123, 42)
ESTIMATE_CONTACT_RGB = (122, 5, 114)
TRUTH_CONTACT_RGB = (250, 76, 80)
# Opacity of the estimated object beside the true one and over it; outline width in pixels.
_GHOST_ALPHA = 0.85
_GHOST_ALPHA_OVER_TRUTH = 0.3
_OUTLINE_PX = 2


class CameraView(NamedTuple):
    """A PyBullet camera as it rendered an image.

    Attributes:
        view: PyBullet's 16-element view matrix (column-major).
        projection: PyBullet's 16-element projection matrix (column-major).
        size_px: (width, height) of the image, px.
    """

    view: Sequence[float]
    projection: Sequence[float]
    size_px: tuple[int, int]


def rgba(rgb: tuple[int, int, int]) -> list[float]:
    """An opaque PyBullet colour (0-1) from 0-255 RGB."""
    return [channel / 255.0 for channel in rgb] + [1.0]


def compose(
    camera: CameraView,
    truth_rgb: np.ndarray,
    truth_mask: np.ndarray,
    estimate_rgb: np.ndarray,
    estimate_mask: np.ndarray,
    truth_contact_world: np.ndarray | None,
    estimate_contact_world: np.ndarray | None,
) -> np.ndarray:
    """The estimate drawn over the truth: an (H, W, 3) uint8 image.

    Where the estimated object lies beside the true one it is nearly opaque; over it, a tint,
    so the green shows through; both outlines are drawn solid on top. Each contact is a disc
    with a dark rim, the true one larger so that it still shows under a close estimate.

    Args:
        camera: The camera both images were rendered with.
        truth_rgb: (H, W, 3) uint8, the scene with the true object in :data:`TRUTH_RGB`.
        truth_mask: (H, W) bool, the true object's pixels in ``truth_rgb``.
        estimate_rgb: (H, W, 3) uint8, the scene with the estimated object instead.
        estimate_mask: (H, W) bool, the estimated object's pixels in ``estimate_rgb``.
        truth_contact_world: (3,) m, world frame, the true contact point, or None.
        estimate_contact_world: (3,) m, world frame, the estimated contact point, or None.
    """
    rgb = truth_rgb.astype(float)
    ghost = estimate_mask
    alpha = np.where(truth_mask, _GHOST_ALPHA_OVER_TRUTH, _GHOST_ALPHA)[ghost, None]
    rgb[ghost] = (1 - alpha) * rgb[ghost] + alpha * estimate_rgb[ghost]
    rgb[binary_dilation(truth_mask, iterations=_OUTLINE_PX) & ~truth_mask] = TRUTH_RGB
    rgb[ghost & ~binary_erosion(ghost, iterations=_OUTLINE_PX)] = ESTIMATE_RGB
    radius_px = max(3.0, 0.01 * camera.size_px[1])
    for point, colour, scale in (
        (truth_contact_world, TRUTH_CONTACT_RGB, 1.6),
        (estimate_contact_world, ESTIMATE_CONTACT_RGB, 1.0),
    ):
        if point is not None:
            _draw_disc(rgb, project(camera, point), scale * radius_px, colour)
    return np.round(rgb).astype(np.uint8)


def project(camera: CameraView, world_p: np.ndarray) -> np.ndarray | None:
    """Pixel (column, row) of a (3,) world point, px; None behind the camera."""
    view_m = np.asarray(camera.view, float).reshape(4, 4).T  # PyBullet matrices are column-major
    projection_m = np.asarray(camera.projection, float).reshape(4, 4).T
    clip = projection_m @ view_m @ np.append(np.asarray(world_p, float), 1.0)
    if clip[3] <= 0:
        return None
    ndc = clip[:3] / clip[3]
    width_px, height_px = camera.size_px
    return np.array([(ndc[0] + 1) / 2 * width_px, (1 - ndc[1]) / 2 * height_px])


def _draw_disc(
    rgb: np.ndarray, center_px: np.ndarray | None, radius_px: float, colour: tuple[int, int, int]
) -> None:
    """Paints a filled disc with a dark rim into an (H, W, 3) image, in place."""
    if center_px is None:
        return
    rows, cols = np.ogrid[: rgb.shape[0], : rgb.shape[1]]
    distance = np.hypot(cols + 0.5 - center_px[0], rows + 0.5 - center_px[1])
    rgb[distance <= radius_px + 1.0] = (20, 20, 20)
    rgb[distance <= radius_px] = colour
