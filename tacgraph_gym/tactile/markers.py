r"""Markers tracked from a pad's RGB image, as a real GelSight pipeline measures them.

A GelSight Mini gives one RGB image per frame. The marker field (how far each printed dot has
moved since the sensor's rest image) is measured from the images alone:

1. **Detection** (:func:`detect_markers`): a dot is a blob of darkness against the gel's own
   light. The background is the image with its dots filled in (a grey closing) and smoothed
   (OpenCV's ``morphologyEx`` and ``GaussianBlur``, as ``scipy.ndimage`` defines them). A
   pixel counts if it lies both ``min_darkness`` levels below the background and
   ``min_contrast`` of the way from the background down to the dots' colour (the image's
   darkest level), so dots are found under bright LED stripes and in dark, vignetted corners
   alike. Each blob (OpenCV's ``connectedComponents``) of plausible area that the image's
   edge does not cut gives its darkness-weighted centroid (sub-pixel).
2. **The rest grid** (:func:`rest_markers`): the dots of the sensor's rest image (nothing
   touching), sorted into the printed grid, row by row. Everything downstream (the models'
   marker inputs) is in this order.
3. **Tracking** (:class:`MarkerTracker`): each new frame's detections are matched to the
   markers' predicted places with the Hungarian assignment
   (``scipy.optimize.linear_sum_assignment``) inside a gate of ``gate_px``. The prediction is
   the last frame's field plus its last change (constant velocity); the markers it leaves
   unmatched get a second assignment among the unclaimed dots from the last frame's field
   (a dot that stopped or turned, where the shear's gradient is steep). Tracked frame to
   frame, as a camera at 25 Hz sees a poke, a shear of a whole marker pitch (the paper's
   pokes reach 18 px on an 18 px grid) is followed a few pixels at a time; matched from the
   rest image alone it would land dots on their neighbours' places.

A marker without a match in a frame is *lost* for that frame: it was pushed out of the image
(or far enough that the image's edge cuts its dot), moved farther than the gate, or merged
with a neighbour. Two dots merged into a blob too large for one dot are both lost; two closer
than about 3 px form one round blob at their midpoint, matched to one of them, and the other
is lost.
Its shift is then its prediction moved by the median change of its found grid neighbours
(or the prediction alone when none is found), and it is tracked again from there in the next
frame; :attr:`TrackedMarkers.found` says which markers were measured.

Pixel coordinates are (u, v) = (column, row), as ``PadReading.marker_rest_px``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from estimation.config_checks import check_fields

__all__ = [
    "MARKER_FIELDS",
    "STREAM_FRAMES",
    "MarkerTracker",
    "MarkerTrackerConfig",
    "MarkerTrackingError",
    "TrackedMarkers",
    "detect_markers",
    "rest_markers",
]

#: Where a marker field comes from: the renderer's truth, or tracked from the images.
MARKER_FIELDS = ("renderer", "tracked")
#: Images a poke streams (the observed one included) wherever the markers are tracked.
STREAM_FRAMES = 3

_NO_MATCH = 1e6  # the assignment's cost of a pair outside the gate


class MarkerTrackingError(ValueError):
    """A rest image whose dots do not form the expected grid."""


@dataclass(frozen=True)
class MarkerTrackerConfig:
    """How markers are found and matched. Lengths in px of the image tracked.

    Attributes:
        dot_radius_px: The printed dots' radius in the image (the simulated pad's: 2.7 px).
        background_sigma_px: Smoothing of the background the dots are dark against.
        min_darkness: Levels (0-255) a pixel must lie below the background to count.
        min_contrast: ... and this fraction of the way from the background to the dots'
            colour.
        min_area_fraction: Smallest blob, as a fraction of a dot's area (smaller: noise, or a
            dot mostly off the image).
        max_area_fraction: Largest blob, likewise (larger: dots merged).
        gate_px: Farthest a detection may lie from a marker's prediction and still be it.
    """

    dot_radius_px: float = 2.7
    background_sigma_px: float = 6.0
    min_darkness: float = 12.0
    min_contrast: float = 0.8
    min_area_fraction: float = 0.25
    max_area_fraction: float = 1.3
    gate_px: float = 7.0

    def __post_init__(self) -> None:
        check_fields(
            self,
            positive=(
                "dot_radius_px",
                "background_sigma_px",
                "min_darkness",
                "gate_px",
                "max_area_fraction",
            ),  # fmt: skip
            non_negative=("min_area_fraction",),
            fractions=("min_contrast",),
        )
        if not self.min_area_fraction < self.max_area_fraction:
            raise ValueError(
                f"MarkerTrackerConfig.min_area_fraction ({self.min_area_fraction}) must be below "
                f"max_area_fraction ({self.max_area_fraction})"
            )

    @classmethod
    def for_pad(cls, dot_radius_px: float, **overrides: float) -> MarkerTrackerConfig:
        """Settings scaled to a pad whose dots have ``dot_radius_px`` (e.g. a 240 x 320 Mini).

        The smoothing and the gate grow with the dots; ``overrides`` set any field.
        """
        scale = dot_radius_px / cls.dot_radius_px
        fields = {
            "dot_radius_px": dot_radius_px,
            "background_sigma_px": cls.background_sigma_px * scale,
            "gate_px": cls.gate_px * scale,
        }
        return cls(**{**fields, **overrides})


class TrackedMarkers(NamedTuple):
    """The marker field measured in one frame.

    Attributes:
        shift_px: (M, 2) each rest marker's displacement, px (a lost one's: its prediction).
        found: (M,) whether each marker was matched to a detection in this frame.
        detections_px: (N, 2) every dot found in the frame, px.
    """

    shift_px: np.ndarray
    found: np.ndarray
    detections_px: np.ndarray


def _gray(rgb: np.ndarray, name: str = "rgb") -> np.ndarray:
    """The mean of an image's three channels, float32 levels (exactly ``rgb.mean(axis=2)``)."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] < 3 or rgb.shape[1] < 3:
        raise ValueError(f"{name} must be an (H, W, 3) image, got shape {rgb.shape}")
    if not np.issubdtype(rgb.dtype, np.number) or not np.isfinite(rgb).all():
        raise ValueError(f"{name} must hold finite numbers (uint8 levels 0-255)")
    if rgb.dtype == np.uint8:  # an exact integer sum, then one rounding: as the float mean
        total = rgb[..., 0].astype(np.uint16) + rgb[..., 1] + rgb[..., 2]
        return total.astype(np.float32) / np.float32(3.0)
    return rgb.astype(np.float32).mean(axis=2)


def _disk(half: int) -> np.ndarray:
    """A (2 half + 1)-square uint8 footprint of the disk of radius ``half + 0.5`` px."""
    offsets = np.arange(-half, half + 1)
    return ((offsets[:, None] ** 2 + offsets[None] ** 2) <= (half + 0.5) ** 2).astype(np.uint8)


def _percentile(values: np.ndarray, percent: float) -> float:
    """``np.percentile(values, percent)`` (linear), by a partial sort of two elements."""
    flat = values.ravel()
    position = percent / 100.0 * (flat.size - 1)
    low = int(np.floor(position))
    high = min(low + 1, flat.size - 1)
    below, above = np.partition(flat, (low, high))[[low, high]].astype(float)
    return float(below + (position - low) * (above - below))


def detect_markers(
    rgb: np.ndarray, config: MarkerTrackerConfig | None = None, keep_edge: bool = False
) -> np.ndarray:
    """The dark dots of an (H, W, 3) pad image: (N, 2) sub-pixel centres (u, v), px.

    ``keep_edge`` keeps the blobs that the image's edge cuts (their centres are biased
    inward by up to about a radius).

    Raises:
        ValueError: For an array that is not an (H, W, 3) image of finite levels.
    """
    import cv2  # here: the constants above import without OpenCV

    config = config or MarkerTrackerConfig()
    gray = _gray(rgb)
    # The background without the dots: a grey closing fills each dot in before smoothing.
    # A disk just wider than a dot: wider dark features (a contact's shading) stay. The
    # borders repeat the edge's pixels (as ``scipy.ndimage``'s "nearest").
    closed = cv2.morphologyEx(
        gray,
        cv2.MORPH_CLOSE,
        _disk(int(np.ceil(config.dot_radius_px + 1.0))),
        borderType=cv2.BORDER_REPLICATE,
    )
    sigma = config.background_sigma_px / 3
    size = 2 * int(4.0 * sigma + 0.5) + 1  # four sigmas each side
    background = cv2.GaussianBlur(closed, (size, size), sigma, borderType=cv2.BORDER_REPLICATE)
    darkness = np.clip(background - gray, 0.0, None)
    # The dots' colour: the darkest levels of the image (dots cover most of the gel's light).
    floor = _percentile(gray, 0.5)
    depth = np.maximum(background - floor, config.min_darkness)
    mask = (darkness > config.min_darkness) & (darkness > config.min_contrast * depth)
    count, labels = cv2.connectedComponents(mask.view(np.uint8), connectivity=4)
    if count <= 1:  # the background alone
        return np.zeros((0, 2))
    # Each blob's area and darkness-weighted centroid, over the blobs' pixels only (label 0
    # is the background).
    pixels = np.flatnonzero(mask)
    label = labels.ravel()[pixels]
    weight = darkness.ravel()[pixels].astype(float)
    rows, cols = np.divmod(pixels, mask.shape[1])
    areas = np.bincount(label, minlength=count)[1:]
    dot_area = np.pi * config.dot_radius_px**2
    keep = (areas >= config.min_area_fraction * dot_area) & (
        areas <= config.max_area_fraction * dot_area
    )
    # A blob cut by the image's edge is part of a dot whose centre it would misplace.
    if not keep_edge:
        edge = np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])
        keep[np.unique(edge[edge > 0]) - 1] = False
    if not keep.any():
        return np.zeros((0, 2))
    total = np.bincount(label, weight, count)[1:]
    u = np.bincount(label, weight * cols, count)[1:] / total
    v = np.bincount(label, weight * rows, count)[1:] / total
    return np.column_stack([u, v])[keep]


def rest_markers(
    rest_rgb: np.ndarray, grid: tuple[int, int], config: MarkerTrackerConfig | None = None
) -> np.ndarray:
    """The markers of a sensor's rest image, in grid order: (rows * cols, 2) (u, v) px.

    Where the print sits so far off centre that some dots lie off the image, the regular grid
    is fitted to the dots found (an affine map from grid index to pixel) and the missing
    markers are placed where it puts them; the tracker then finds them lost until they move
    into view. A dot that the image's edge cuts is placed by the same fit (its blob's
    centroid lies inward of its centre).

    Args:
        rest_rgb: (H, W, 3) image with nothing touching the gel.
        grid: (rows, cols) of the printed marker grid.
        config: The detector's settings.

    Raises:
        MarkerTrackingError: If the dots do not form such a grid (fewer than half of them
            found, or two on one grid place); the message says what was found.
    """
    rows, cols = (int(n) for n in grid)
    # A dot the edge cuts still belongs to the grid (a sensor whose print sits off centre).
    found = detect_markers(rest_rgb, config, keep_edge=True)
    count = rows * cols
    if len(found) < max(4, (count + 1) // 2):
        raise MarkerTrackingError(
            f"the rest image shows {len(found)} marker dots where a {rows} x {cols} grid has "
            f"{count}; take it with nothing touching the gel, or check the grid and "
            "MarkerTrackerConfig.dot_radius_px"
        )
    height, width = np.shape(rest_rgb)[:2]
    centre = np.array([width / 2 - 0.5, height / 2 - 0.5])
    # Grid indices (column, row) relative to the dot nearest the image centre, refined by an
    # affine fit of index to pixel.
    distance = np.linalg.norm(found[:, None] - found[None], axis=2)
    np.fill_diagonal(distance, np.inf)
    pitch = float(np.median(distance.min(axis=1)))
    anchor = found[np.argmin(np.linalg.norm(found - centre, axis=1))]
    index = np.rint((found - anchor) / pitch)
    for _ in range(3):
        design = np.column_stack([index, np.ones(len(index))])
        affine, *_ = np.linalg.lstsq(design, found, rcond=None)  # [c, r, 1] @ affine = (u, v)
        index = np.rint((found - affine[2]) @ np.linalg.inv(affine[:2]))
    low, high = index.min(axis=0), index.max(axis=0)
    if (high - low + 1 > [cols, rows]).any():
        raise MarkerTrackingError(
            f"the rest image's {len(found)} dots span {int(high[0] - low[0] + 1)} columns and "
            f"{int(high[1] - low[1] + 1)} rows, more than the {rows} x {cols} grid"
        )
    # Of the grid's placements over the dots found, the one that leaves the fewest missing
    # markers where a dot would have been seen (centre in the image), then the one centred
    # best in the image.
    best = None
    for c0 in range(int(high[0]) - cols + 1, int(low[0]) + 1):
        for r0 in range(int(high[1]) - rows + 1, int(low[1]) + 1):
            cc, rr = np.meshgrid(np.arange(cols) + c0, np.arange(rows) + r0)
            places = np.column_stack([cc.ravel(), rr.ravel(), np.ones(count)]) @ affine
            slot = ((index[:, 1] - r0) * cols + (index[:, 0] - c0)).astype(int)
            missing = np.setdiff1d(np.arange(count), slot)
            seen = places[missing]
            visible = (seen >= 0) & (seen <= [width - 1, height - 1])
            middle = places.mean(axis=0)
            score = (int(visible.all(axis=1).sum()), float(np.linalg.norm(middle - centre)))
            if best is None or score < best[0]:
                best = (score, places, slot, (c0, r0))
    assert best is not None
    _, places, slot, (c0, r0) = best
    if len(np.unique(slot)) < len(slot):
        raise MarkerTrackingError(
            "two of the rest image's dots fall on one place of the grid; is the grid another "
            f"than {rows} x {cols}, or the camera rolled?"
        )
    # A dot the image's edge cuts has its centroid pulled inward: it keeps its place on the
    # grid fitted to the whole dots instead (the tracker finds it lost until it moves into
    # view).
    whole = detect_markers(rest_rgb, config)
    cut = np.ones(len(found), bool)
    if len(whole):
        cut = np.linalg.norm(found[:, None] - whole[None], axis=2).min(axis=1) > 1e-6
    if cut.any() and (~cut).sum() >= 3:
        design = np.column_stack([index[~cut], np.ones(int((~cut).sum()))])
        affine, *_ = np.linalg.lstsq(design, found[~cut], rcond=None)
        cc, rr = np.meshgrid(np.arange(cols) + c0, np.arange(rows) + r0)
        places = np.column_stack([cc.ravel(), rr.ravel(), np.ones(count)]) @ affine
    places[slot[~cut]] = found[~cut]
    return places


def _grid_neighbours(grid: tuple[int, int]) -> np.ndarray:
    """Each marker's (up to 8) neighbours on the grid: (M, 8) indices, -1 past the last."""
    rows, cols = grid
    index = np.arange(rows * cols).reshape(rows, cols)
    neighbours = np.full((rows * cols, 8), -1)
    for r in range(rows):
        for c in range(cols):
            block = index[max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2].ravel()
            block = block[block != index[r, c]]
            neighbours[index[r, c], : len(block)] = block
    return neighbours


def _found_neighbour_median(
    change: np.ndarray, found: np.ndarray, neighbours: np.ndarray
) -> np.ndarray:
    """The median (L, 2) change of each row of ``neighbours``' found markers (0 for none).

    Args:
        change: (M, 2) every marker's change, px.
        found: (M,) which markers were found.
        neighbours: (L, 8) marker indices, -1 for no marker.
    """
    valid = (neighbours >= 0) & found[neighbours]
    values = np.where(valid[..., None], change[neighbours], np.inf)
    values.sort(axis=1)  # the found ones first, in order
    count = valid.sum(axis=1)
    rows = np.arange(len(neighbours))
    low, high = (np.maximum(count - 1, 0) // 2), count // 2
    median = (values[rows, low] + values[rows, np.minimum(high, 7)]) / 2  # as np.median
    return np.where(count[:, None] > 0, median, 0.0)


class MarkerTracker:
    """Tracks one pad's markers through a stream of frames (see the module docstring).

    Args:
        rest_px: (M, 2) the markers' rest centres (u, v) px, in grid order (e.g. from
            :func:`rest_markers`).
        grid: (rows, cols) of the grid, rows * cols = M.
        config: The detector's and the matcher's settings.

    Raises:
        ValueError: For a rest grid that is not (rows * cols, 2) finite px.
    """

    def __init__(
        self,
        rest_px: np.ndarray,
        grid: tuple[int, int],
        config: MarkerTrackerConfig | None = None,
    ):
        self.config = config or MarkerTrackerConfig()
        self.grid = (int(grid[0]), int(grid[1]))
        rest = np.asarray(rest_px, dtype=float)
        count = self.grid[0] * self.grid[1]
        if rest.shape != (count, 2) or not np.isfinite(rest).all():
            raise ValueError(
                f"rest_px must be ({count}, 2) finite px for a {self.grid} grid, got "
                f"shape {rest.shape}"
            )
        self.rest_px = rest
        self._neighbours = _grid_neighbours(self.grid)
        self.reset()

    def reset(self, shift_px: np.ndarray | None = None) -> None:
        """Starts a new stream from the rest grid, or from a known field (M, 2) px.

        Raises:
            ValueError: For a field that is not (M, 2) finite px (the tracker is unchanged).
        """
        if shift_px is None:
            shift = np.zeros_like(self.rest_px)
        else:
            shift = np.array(shift_px, dtype=float)
            if shift.shape != self.rest_px.shape or not np.isfinite(shift).all():
                raise ValueError(
                    f"shift_px must be {self.rest_px.shape} finite px, got shape {shift.shape}"
                )
        self.shift_px = shift
        self._velocity_px = np.zeros_like(self.rest_px)

    def update(self, rgb: np.ndarray) -> TrackedMarkers:
        """Tracks the next (H, W, 3) frame of the stream; returns its field.

        Raises:
            ValueError: For an array that is not an (H, W, 3) image (the tracker is unchanged).
        """
        detected = detect_markers(rgb, self.config)
        predicted = self.shift_px + self._velocity_px
        found = np.zeros(len(self.rest_px), bool)
        shift = predicted.copy()
        if len(detected):
            claimed = self._match(detected, predicted, np.arange(len(self.rest_px)), found, shift)
            # A dot whose motion stopped or turned (where the shear's gradient is steep) can
            # lie beyond the gate of its constant-velocity prediction: the markers still
            # unmatched get a second look from where they were last, among the dots unclaimed.
            unmatched = np.flatnonzero(~found)
            free = np.setdiff1d(np.arange(len(detected)), claimed)
            if len(unmatched) and len(free):
                self._match(detected[free], self.shift_px, unmatched, found, shift)
        change = shift - predicted
        lost = np.flatnonzero(~found)
        if len(lost):
            shift[lost] += _found_neighbour_median(change, found, self._neighbours[lost])
        self._velocity_px = shift - self.shift_px
        self.shift_px = shift
        return TrackedMarkers(shift.copy(), found, detected)

    def _match(
        self,
        detected: np.ndarray,
        predicted: np.ndarray,
        markers: np.ndarray,
        found: np.ndarray,
        shift: np.ndarray,
    ) -> np.ndarray:
        """Matches ``markers`` to the (D, 2) ``detected`` dots near their predicted places.

        A marker matches within the gate of ``predicted`` (M, 2) shifts; the matched ones are
        marked in ``found`` and their ``shift`` written.

        Returns:
            The indices of the detected dots that were matched.
        """
        from scipy.optimize import linear_sum_assignment

        where = self.rest_px[markers] + predicted[markers]
        offset = where[:, None, :] - detected[None, :, :]
        distance = np.hypot(offset[..., 0], offset[..., 1])
        cost = np.where(distance <= self.config.gate_px, distance, _NO_MATCH)
        rows, cols = linear_sum_assignment(cost)
        good = cost[rows, cols] < _NO_MATCH
        matched = markers[rows[good]]
        found[matched] = True
        shift[matched] = detected[cols[good]] - self.rest_px[matched]
        return cols[good]

    def track(self, images: list[np.ndarray] | tuple[np.ndarray, ...]) -> TrackedMarkers:
        """Tracks a whole stream from rest; returns the last frame's field.

        Raises:
            ValueError: For an empty stream or a frame that is not an (H, W, 3) image.
        """
        if len(images) == 0:
            raise ValueError("track needs at least one frame")
        self.reset()
        tracked = None
        for rgb in images:
            tracked = self.update(rgb)
        assert tracked is not None
        return tracked
