"""``tacgraph track-markers``: the marker tracker against the renderer's truth.

Every grasp of every object is pressed by the paper's three pokes; both pads stream
``stream_frames`` images a poke (``WorldConfig.pad_stream_frames``), and
:class:`~tacgraph_gym.tactile.markers.MarkerTracker`, started from the sensor's own rest image,
follows them. Its field is compared, dot by dot, with the renderer's
(``PadReading.marker_shift_px``), under each sensor condition:

- ``nominal``: the default pad on both sides;
- ``held-out``: a sensor pair drawn per grasp just outside the training range
  (:data:`~tacgraph_gym.tactile.sensors.HELD_OUT_BAND`);
- ``twice``: a pair drawn at twice the variation (band 0-2), the robustness goal's level.

Per condition the page gives the dots found, the error of those found (median and 95th
percentile) in and out of contact and at the largest shears (true shift above 10 px), the
share matched to a wrong dot (error above 2 px), the dots pushed out of the image, and the
most any one pad lost: of all its dots, and of the dots whose whole disc is still in the
image (the others cannot be measured by any tracker).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from estimation.config_checks import check_fields
from policies.markdown import section
from tacgraph_gym.tactile.markers import STREAM_FRAMES

__all__ = ["CONDITIONS", "MarkerEvalConfig", "evaluate_markers", "markers_markdown"]

#: Sensor conditions, by name: the band each grasp's sensor pair is drawn in (None: nominal).
CONDITIONS: dict[str, tuple[float, float] | None] = {
    "nominal": None,
    "held-out": (1.0, 1.5),
    "twice": (0.0, 2.0),
}
#: Dots whose true shift exceeds this count as "at the largest shears", px.
LARGE_SHEAR_PX = 10.0


@dataclass(frozen=True)
class MarkerEvalConfig:
    """One tracking evaluation.

    Attributes:
        objects: Objects (names or procedural pegs) to grasp.
        grasps: Grasps per object (seeds ``seed`` ... ``seed + grasps - 1``).
        seed: The first grasp's seed; the sensor pairs are drawn from it too.
        stream_frames: Images a poke streams, the observed one included.
        conditions: Names from :data:`CONDITIONS`.
    """

    objects: tuple[str, ...] = (
        "slanted_rectangle",
        "wrench",
        "screwdriver",
        "procedural-test-000",
        "procedural-test-001",
        "procedural-test-002",
    )
    grasps: int = 5
    seed: int = 5000
    stream_frames: int = STREAM_FRAMES
    conditions: tuple[str, ...] = ("nominal", "held-out", "twice")

    def __post_init__(self) -> None:
        check_fields(self, positive=("grasps", "stream_frames"), non_negative=("seed",))
        if not self.objects:
            raise ValueError("--objects must name at least one object")
        unknown = [name for name in self.conditions if name not in CONDITIONS]
        if unknown or not self.conditions or len(set(self.conditions)) < len(self.conditions):
            raise ValueError(
                f"--conditions takes some of {', '.join(CONDITIONS)}, each once, got "
                f"{', '.join(self.conditions) or 'none'}"
            )


def _pad_rows(config: MarkerEvalConfig, condition: str, name: str) -> list[dict[str, Any]]:
    """One row per (grasp, frame, pad) of ``name`` under ``condition``: dot-wise arrays."""
    from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
    from tacgraph_gym.sim.world import TactileWorld, WorldConfig
    from tacgraph_gym.tactile.data import pad_trackers
    from tacgraph_gym.tactile.pad import GelPadConfig
    from tacgraph_gym.tactile.sensors import SensorPair, SensorVariation, sensor_rng

    rows = []
    band = CONDITIONS[condition]
    for seed in range(config.seed, config.seed + config.grasps):
        if band is None:
            pair = SensorPair(GelPadConfig(), GelPadConfig(), 1.0)
        else:
            pair = SensorVariation().draw_pair(sensor_rng(seed), band=band)
        world_config = WorldConfig(
            object=name,
            pad=pair.left,
            right_pad=pair.right,
            grasp=pair.grasp(),
            pad_stream_frames=config.stream_frames,
        )
        trackers = pad_trackers(pair)
        with TactileWorld(world_config) as world:
            frames = [world.reset(seed=seed)]
            for poke in PAPER_POKES:
                try:
                    frames.append(world.poke(poke))
                except (RuntimeError, ValueError):  # a start pose that touches
                    continue
        for frame in frames:
            for side, tracker in zip(("left", "right"), trackers, strict=True):
                reading = getattr(frame, side)
                tracked = tracker.track((*reading.stream_rgb, reading.rgb))
                truth = reading.marker_shift_px
                where = reading.marker_rest_px + truth
                height, width = reading.rgb.shape[:2]
                radius = (pair.left if side == "left" else pair.right).marker_radius_px
                whole = (where >= radius) & (where <= [width - 1 - radius, height - 1 - radius])
                centre_in = ((where >= 0) & (where <= [width - 1, height - 1])).all(axis=1)
                pixel = np.clip(np.rint(where[:, ::-1]).astype(int), 0, [height - 1, width - 1])
                depth = reading.depth_m[pixel[:, 0], pixel[:, 1]]
                rows.append(
                    {
                        "t": frame.t,
                        "found": tracked.found,
                        "error_px": np.linalg.norm(tracked.shift_px - truth, axis=1),
                        "shift_px": np.linalg.norm(truth, axis=1),
                        "contact": depth > world_config.pad.contact_threshold_m,
                        "whole": whole.all(axis=1),
                        "left_image": ~centre_in,
                    }
                )
    return rows


def _summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The condition's figures (see the module docstring)."""

    def joined(key: str, pokes_only: bool = False) -> np.ndarray:
        return np.concatenate([row[key] for row in rows if row["t"] > 0 or not pokes_only])

    found, error = joined("found"), joined("error_px")
    contact, shift = joined("contact"), joined("shift_px")

    def quantiles(mask: np.ndarray) -> tuple[float, float]:
        values = error[found & mask]
        if values.size == 0:
            return float("nan"), float("nan")
        return float(np.median(values)), float(np.percentile(values, 95))

    pokes = [row for row in rows if row["t"] > 0]
    return {
        "pads": len(rows),
        "dots": int(found.size),
        "found": float(found.mean()),
        "contact": quantiles(contact),
        "no_contact": quantiles(~contact),
        "large_shear": quantiles(shift > LARGE_SHEAR_PX),
        "large_shear_dots": int((shift > LARGE_SHEAR_PX).sum()),
        "all": quantiles(np.ones_like(found)),
        "wrong": float(np.mean(error[found] > 2.0)) if found.any() else 0.0,
        "left_image": float(joined("left_image").mean()),
        "worst_pad_lost": max((1.0 - row["found"].mean() for row in pokes), default=0.0),
        "worst_pad_lost_whole": max(
            (1.0 - row["found"][row["whole"]].mean() for row in pokes if row["whole"].any()),
            default=0.0,
        ),
        "largest_shift_px": float(shift.max()),
    }


def evaluate_markers(config: MarkerEvalConfig, progress: bool = True) -> dict[str, Any]:
    """Tracks every pad of every grasp under every condition; returns the figures."""
    from tqdm import tqdm

    start = time.perf_counter()
    result: dict[str, Any] = {"config": {**config.__dict__}, "conditions": {}}
    jobs = [(c, name) for c in config.conditions for name in config.objects]
    rows: dict[str, list[dict[str, Any]]] = {c: [] for c in config.conditions}
    for condition, name in tqdm(jobs, desc="track-markers", disable=not progress):
        rows[condition] += _pad_rows(config, condition, name)
    for condition, condition_rows in rows.items():
        result["conditions"][condition] = _summary(condition_rows)
    result["wall_s"] = time.perf_counter() - start
    return result


def _pair(values: tuple[float, float]) -> str:
    median, p95 = values
    return "—" if np.isnan(median) else f"{median:.3f} / {p95:.2f}"


def markers_markdown(result: dict[str, Any], stamp_line: str) -> str:
    """The page: one row per sensor condition."""
    config = result["config"]
    lines = ["## Markers tracked from the images, against the renderer's truth", ""]
    lines += [stamp_line + ".", ""]
    lines.append(
        f"Objects {', '.join(config['objects'])}; {config['grasps']} grasps each from seed "
        f"{config['seed']}, the rest grasp and the paper's three pokes, both pads, "
        f"{config['stream_frames']} images streamed a poke. Errors in px, median / 95th "
        f"percentile, of the dots found; large shears: true shift above {LARGE_SHEAR_PX:.0f} px."
    )
    header = ["sensors", "pads", "found", "error, in contact", "out of contact",
              "large shears", "wrong dot", "left the image", "most lost, one pad",
              "... of dots wholly inside", "largest shift px"]  # fmt: skip
    rows = []
    for condition, row in result["conditions"].items():
        rows.append(
            [condition, str(row["pads"]), f"{row['found']:.1%}", _pair(row["contact"]),
             _pair(row["no_contact"]), _pair(row["large_shear"]), f"{row['wrong']:.2%}",
             f"{row['left_image']:.1%}", f"{row['worst_pad_lost']:.1%}",
             f"{row['worst_pad_lost_whole']:.1%}", f"{row['largest_shift_px']:.1f}"]
        )  # fmt: skip
    lines += section("Tracking error by sensor condition", header, rows)
    return "\n".join(lines) + "\n"
