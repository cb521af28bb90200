r"""Markers tracked from a pad's RGB image: a first try for issue 24. A notebook tool.

Not part of the package: the script behind the entry "Markers tracked from the image, first
try" in ``docs/experiments.md``. It measures the tracker below against the renderer's truth on
the paper's pokes:

    python experiments/marker_tracking.py --objects wrench,cylinder,rectangle --seeds 0:3

What it does, as a real GelSight pipeline would:

A GelSight Mini gives one RGB image per frame; the marker field (where each printed dot has
moved since the rest image) is measured from it. :func:`detect_markers` finds the dark dots:
each pixel's darkness against a smoothed background (``scipy.ndimage``), thresholded,
labelled into blobs, and each blob's darkness-weighted centroid (sub-pixel). :func:`track_markers`
matches the detections to the rest grid with the Hungarian assignment
(``scipy.optimize.linear_sum_assignment``) around a predicted motion: the rest grid moved by
an affine field fitted to the previous round's matches, from none at first, for a few rounds.
A shear of a whole marker pitch (the paper's pokes reach 18 px on 18 px spacing) would make a
plain nearest-neighbour match jump a row; the affine prediction carries it. A dot that leaves
the pad, merges with another or is not found within ``gate_px`` of its prediction is reported
as lost (``found`` False, its shift the prediction's).

Arrays in, arrays out; pixel coordinates are (u, v) = (column, row), as the renderer's
``PadReading.marker_rest_px`` and ``marker_shift_px``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy import ndimage
from scipy.optimize import linear_sum_assignment

from estimation.config_checks import check_fields

__all__ = ["MarkerTrackerConfig", "TrackedMarkers", "detect_markers", "track_markers"]


@dataclass(frozen=True)
class MarkerTrackerConfig:
    """How markers are found and matched. Lengths in px.

    Attributes:
        dot_radius_px: The printed dots' radius in the image (the simulated pad's: 2.7 px).
        background_sigma_px: Smoothing of the background the dots are dark against.
        min_darkness: Levels (0-255) a pixel must be below the background to count.
        min_contrast: ... and this fraction of the background's level.
        min_area_fraction: Smallest blob, as a fraction of a dot's area (smaller: noise, or a
            dot mostly off the image).
        max_area_fraction: Largest blob, likewise (larger: dots merged).
        gate_px: Farthest a detection may lie from a marker's prediction and still be it.
        rounds: Assignment rounds, each with the affine motion of the last.
    """

    dot_radius_px: float = 2.7
    background_sigma_px: float = 6.0
    min_darkness: float = 12.0
    min_contrast: float = 0.4
    min_area_fraction: float = 0.25
    max_area_fraction: float = 2.5
    gate_px: float = 7.0
    rounds: int = 4

    def __post_init__(self) -> None:
        check_fields(
            self,
            positive=(
                "dot_radius_px",
                "background_sigma_px",
                "min_darkness",
                "gate_px",
                "rounds",
                "max_area_fraction",
            ),  # fmt: skip
            non_negative=("min_area_fraction",),
        )


class TrackedMarkers(NamedTuple):
    """The marker field measured from one image.

    Attributes:
        shift_px: (M, 2) each rest marker's displacement, px (the prediction's for a lost one).
        found: (M,) whether each marker was matched to a detection.
        detections_px: (N, 2) every dot found, px.
    """

    shift_px: np.ndarray
    found: np.ndarray
    detections_px: np.ndarray


def detect_markers(rgb: np.ndarray, config: MarkerTrackerConfig | None = None) -> np.ndarray:
    """The dark dots of an (H, W, 3) uint8 pad image: (N, 2) sub-pixel centres (u, v), px."""
    config = config or MarkerTrackerConfig()
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"a pad image is (H, W, 3), got shape {rgb.shape}")
    gray = rgb.astype(float).mean(axis=2)
    # The background without the dots: a grey closing fills each dot in before smoothing.
    size = int(2 * np.ceil(2 * config.dot_radius_px) + 1)
    background = ndimage.gaussian_filter(
        ndimage.grey_closing(gray, size=(size, size)), config.background_sigma_px / 3
    )
    darkness = np.clip(background - gray, 0.0, None)
    # A dot covers most of the gel's light; a stripe's edge only dims it: relative darkness.
    mask = (darkness > config.min_darkness) & (darkness > config.min_contrast * background)
    labels, count = ndimage.label(mask)
    if count == 0:
        return np.zeros((0, 2))
    index = np.arange(1, count + 1)
    areas = ndimage.sum_labels(mask, labels, index)
    dot_area = np.pi * config.dot_radius_px**2
    keep = (areas >= config.min_area_fraction * dot_area) & (
        areas <= config.max_area_fraction * dot_area
    )
    if not keep.any():
        return np.zeros((0, 2))
    centres = ndimage.center_of_mass(darkness, labels, index[keep])
    rows_cols = np.asarray(centres, float).reshape(-1, 2)
    return rows_cols[:, ::-1].copy()  # (row, col) -> (u, v)


def track_markers(
    rgb: np.ndarray, rest_px: np.ndarray, config: MarkerTrackerConfig | None = None
) -> TrackedMarkers:
    """Each rest marker's displacement in an (H, W, 3) image (see the module docstring).

    Args:
        rgb: The pad image.
        rest_px: (M, 2) the markers' rest centres (u, v), px.
        config: The tracker's settings.

    Raises:
        ValueError: For an image or rest grid of the wrong shape.
    """
    config = config or MarkerTrackerConfig()
    rest = np.asarray(rest_px, float)
    if rest.ndim != 2 or rest.shape[1] != 2 or not np.isfinite(rest).all():
        raise ValueError(f"rest_px is (M, 2) finite px, got shape {rest.shape}")
    detected = detect_markers(rgb, config)
    affine = np.zeros((3, 2))  # shift = [u, v, 1] @ affine
    design = np.column_stack([rest, np.ones(len(rest))])
    matched_rest = np.zeros(0, int)
    matched_det = np.zeros(0, int)
    for _ in range(config.rounds):
        if len(detected) == 0:
            break
        predicted = rest + design @ affine
        distance = np.linalg.norm(predicted[:, None, :] - detected[None, :, :], axis=2)
        cost = np.where(distance <= config.gate_px, distance, 1e6)
        rows, cols = linear_sum_assignment(cost)
        good = cost[rows, cols] < 1e6
        matched_rest, matched_det = rows[good], cols[good]
        if len(matched_rest) < 3:
            break
        shifts = detected[matched_det] - rest[matched_rest]
        affine, *_ = np.linalg.lstsq(design[matched_rest], shifts, rcond=None)
    shift = design @ affine
    found = np.zeros(len(rest), bool)
    shift[matched_rest] = detected[matched_det] - rest[matched_rest]
    found[matched_rest] = True
    return TrackedMarkers(shift, found, detected)


def track_sequence(
    images: list[np.ndarray], rest_px: np.ndarray, config: MarkerTrackerConfig | None = None
) -> TrackedMarkers:
    """Tracks through a stream of images, each frame from the last (a camera at 25 Hz would).

    Each frame's prediction is the previous frame's field, so a shear of a whole pitch is
    followed a few pixels at a time.
    """
    config = config or MarkerTrackerConfig()
    rest = np.asarray(rest_px, float)
    shift = np.zeros_like(rest)
    found = np.ones(len(rest), bool)
    detected = np.zeros((0, 2))
    for rgb in images:
        detected = detect_markers(rgb, config)
        predicted = rest + shift
        if len(detected) == 0:
            found[:] = False
            continue
        distance = np.linalg.norm(predicted[:, None, :] - detected[None, :, :], axis=2)
        cost = np.where(distance <= config.gate_px, distance, 1e6)
        rows, cols = linear_sum_assignment(cost)
        good = cost[rows, cols] < 1e6
        found = np.zeros(len(rest), bool)
        found[rows[good]] = True
        shift[rows[good]] = detected[cols[good]] - rest[rows[good]]
    return TrackedMarkers(shift, found, detected)


def _stream(world, frame, steps: int, rng: np.random.Generator) -> dict[str, list[np.ndarray]]:
    """Both pads rendered along the in-hand motion from none to the frame's, in ``steps``."""
    from estimation.geometry.se3 import pose_from_rotvec, pose_to_rotvec

    rotvec, translation = pose_to_rotvec(frame.truth.in_hand_T)
    rest = frame.truth.gripper_T_object_rest
    images: dict[str, list[np.ndarray]] = {"left": [], "right": []}
    for k in range(1, steps + 1):
        fraction = k / steps
        in_hand = pose_from_rotvec(fraction * rotvec, fraction * translation)
        left, right = world._pads.render(in_hand @ rest, in_hand, frame.gripper_gap_m, rng)
        images["left"].append(left.rgb)
        images["right"].append(right.rgb)
    images["left"][-1], images["right"][-1] = frame.left.rgb, frame.right.rgb
    return images


def main() -> None:
    """Tracks every pad of the paper's pokes and prints the errors against the truth."""
    import argparse

    from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
    from tacgraph_gym.sim.world import TactileWorld, WorldConfig

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", default="wrench,cylinder,rectangle")
    parser.add_argument("--seeds", default="0:3", help="first:last+1 grasp seeds")
    parser.add_argument(
        "--stream",
        type=int,
        default=0,
        help="track through this many frames along the in-hand motion (0: from rest alone)",
    )
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    first, last = (int(x) for x in args.seeds.split(":"))
    rows = []
    for name in args.objects.split(","):
        with TactileWorld(WorldConfig(object=name)) as world:
            for seed in range(first, last):
                frames = [world.reset(seed=seed)] + [world.poke(poke) for poke in PAPER_POKES]
                for frame in frames:
                    for side in ("left", "right"):
                        reading = getattr(frame, side)
                        if args.stream and frame.t > 0:
                            images = _stream(world, frame, args.stream, rng)[side]
                            tracked = track_sequence(images, reading.marker_rest_px)
                        else:
                            tracked = track_markers(reading.rgb, reading.marker_rest_px)
                        error = np.linalg.norm(tracked.shift_px - reading.marker_shift_px, axis=1)
                        peak = float(np.linalg.norm(reading.marker_shift_px, axis=1).max())
                        height, width = reading.rgb.shape[:2]
                        where = reading.marker_rest_px + reading.marker_shift_px
                        inside = (
                            (where[:, 0] >= 0) & (where[:, 0] <= width - 1)
                            & (where[:, 1] >= 0) & (where[:, 1] <= height - 1)
                        )  # fmt: skip
                        rows.append((name, seed, frame.t, side, peak, tracked.found, error, inside))
    for label, selected in (("rest (t = 0)", [r for r in rows if r[2] == 0]),
                            ("pokes", [r for r in rows if r[2] > 0])):  # fmt: skip
        found = np.concatenate([r[5] for r in selected])
        error = np.concatenate([r[6][r[5]] for r in selected])
        wrong = np.mean(error > 2.0)
        worst = max(1.0 - r[5].mean() for r in selected)
        worst_inside = max(1.0 - r[5][r[7]].mean() for r in selected)
        left_pad = np.mean(np.concatenate([~r[7] for r in selected]))
        print(
            f"{label}: {len(selected)} pads, markers found {found.mean():.1%}, error of found "
            f"median {np.median(error):.3f} px, p95 {np.percentile(error, 95):.2f} px, "
            f"matched to the wrong dot (> 2 px) {wrong:.1%}; most lost on one pad {worst:.1%} "
            f"({worst_inside:.1%} of the dots still in the image; {left_pad:.1%} of all dots "
            "left the image); largest true shift "
            f"{max(r[4] for r in selected):.1f} px"
        )


if __name__ == "__main__":
    main()
