"""``tacgraph eval-tactile``: the tactile models' errors on objects and grasps they never saw.

Per object, ``grasps`` grasps with seeds from ``seed`` on (the training data draws its grasp
seeds from its own generators, and the default objects are the test objects, which it never
grasps). Each grasp gives its rest frame, the paper's three pokes and :data:`RANDOM_POKES`
random ones (random tilt, azimuth, target and force threshold, as in training). The models' raw
outputs (no t = 0 convention) are compared with the simulator's truth:

- ``depth_contact_mae_mm``: mean |predicted - true| depth over the pixels the truth has in
  contact, at the depth model's resolution (true depth mean-pooled to it), all frames.
- ``points_mae_mm``: mean distance from each predicted tactile point (subsampled to 800 a
  pad) to the object's true surface at its current pose, all frames.
- ``translation_mae_mm`` / ``rotation_mae_deg``: norm of the δ_t translation error, and the
  angle of the rotation error, over the poke frames.
- ``force_mae_n`` / ``torque_mae_nmm``: norm of the force and torque errors, poke frames.
- ``contact_precision`` / ``contact_recall`` / ``contact_f1``: predicted contact (force norm
  above the threshold) against ``Frame.in_contact``, all frames (t = 0 frames are the
  negatives).
- ``inference_ms_median`` / ``_p95``: wall time of the three models on both pads (pooling
  included), with ``threads`` torch threads; ``inference_cpu_ms_median`` the process's CPU
  time for the same calls (closer to a dedicated core's wall time on a loaded machine).

A metric with nothing to average (no poke frame, no predicted point) is None.

Each metric is reported per object and over all objects, beside :data:`GOALS`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from estimation.tactile.inputs import pool_depth
from estimation.validate import check_choice, check_positive_int
from tacgraph_gym.tactile.markers import MARKER_FIELDS, STREAM_FRAMES

if TYPE_CHECKING:
    from tacgraph_gym.sim.world import Frame

__all__ = ["GOALS", "RANDOM_POKES", "TactileEvalConfig", "evaluate_tactile"]

#: Random pokes per grasp, after the paper's three.
RANDOM_POKES = 2
#: The models' goals on the test objects: metric -> (bound, "max" or "min").
GOALS = {
    "depth_contact_mae_mm": (0.1, "max"),
    "translation_mae_mm": (0.2, "max"),
    "rotation_mae_deg": (0.5, "max"),
    "force_mae_n": (0.3, "max"),
    "contact_f1": (0.98, "min"),
    "inference_ms_median": (10.0, "max"),
}


@dataclass(frozen=True)
class TactileEvalConfig:
    """One evaluation of the tactile models.

    Attributes:
        objects: Object names or mesh paths.
        grasps: Grasps per object.
        seed: Grasp ``i`` of every object uses world seed ``seed + i``; the random pokes draw
            from ``numpy.random.default_rng([seed, i])``.
        threads: torch CPU threads while timing (1: the one-core budget).
        weights: Folder of model files, or None for the shipped weights.
        marker_field: ``"renderer"`` (the true marker fields) or ``"tracked"`` (tracked from
            the images, three streamed a poke); the timing includes the tracking.
        sensor_band: None for the default pad, else (low, high) the band each grasp's sensor
            pair is drawn in (``SensorVariation.draw_pair``, seeded by the grasp); the source
            gets that pair's rest images.

    Raises:
        ValueError: For no objects, or a count that is not a positive integer.
    """

    objects: tuple[str, ...] = ("slanted_rectangle", "wrench", "screwdriver")
    grasps: int = 20
    seed: int = 1_000_000
    threads: int = 1
    weights: str | None = None
    marker_field: str = "renderer"
    sensor_band: tuple[float, float] | None = None

    def __post_init__(self):
        if not self.objects:
            raise ValueError("--objects must name at least one object")
        check_positive_int("grasps", self.grasps)
        check_positive_int("threads", self.threads)
        check_choice("--marker-field", self.marker_field, MARKER_FIELDS)
        if self.sensor_band is not None and not 0 <= self.sensor_band[0] <= self.sensor_band[1]:
            raise ValueError(f"--sensor-band must be LOW,HIGH with 0 <= LOW <= HIGH, got "
                             f"{self.sensor_band}")  # fmt: skip


class _Tally:
    """Running sums of one object's errors."""

    def __init__(self) -> None:
        self.values: dict[str, list[float]] = {}
        self.depth_sum = self.depth_count = 0.0
        self.tp = self.fp = self.fn = 0

    def add(self, name: str, values) -> None:
        self.values.setdefault(name, []).extend(np.atleast_1d(np.asarray(values, float)).tolist())

    def merge(self, other: _Tally) -> None:
        for name, values in other.values.items():
            self.add(name, values)
        self.depth_sum += other.depth_sum
        self.depth_count += other.depth_count
        self.tp, self.fp, self.fn = self.tp + other.tp, self.fp + other.fp, self.fn + other.fn

    def summary(self) -> dict:
        mean = {name: float(np.mean(v)) for name, v in self.values.items() if v}
        precision = self.tp / max(1, self.tp + self.fp)
        recall = self.tp / max(1, self.tp + self.fn)
        result = {
            "depth_contact_mae_mm": self.depth_sum / max(1.0, self.depth_count),
            "points_mae_mm": mean.get("points_mm"),
            "translation_mae_mm": mean.get("translation_mm"),
            "rotation_mae_deg": mean.get("rotation_deg"),
            "force_mae_n": mean.get("force_n"),
            "torque_mae_nmm": mean.get("torque_nmm"),
            "contact_precision": precision,
            "contact_recall": recall,
            "contact_f1": 2 * precision * recall / max(1e-12, precision + recall),
            "inference_ms_median": float(np.median(self.values["ms"])),
            "inference_ms_p95": float(np.percentile(self.values["ms"], 95)),
            "inference_cpu_ms_median": float(np.median(self.values["cpu_ms"])),
            "frames": len(self.values["ms"]),
            "poke_frames": len(self.values.get("force_n", [])),
            "contact_frames": self.tp + self.fn,
        }
        return result


def _frames(world, grasp_seed: int, rng: np.random.Generator) -> Iterator[Frame]:
    """The grasp's rest frame, the paper's pokes, then the random pokes that can be made."""
    from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
    from tacgraph_gym.sim.pokes import Poke
    from tacgraph_gym.tactile.data import TactileDataConfig

    yield world.reset(seed=grasp_seed)
    for poke in PAPER_POKES:
        yield world.poke(poke)
    for _ in range(RANDOM_POKES):
        poke = Poke.random(rng, TactileDataConfig.force_range_n)  # the training data's
        try:
            yield world.poke(poke)
        except (RuntimeError, ValueError):  # a start pose that touches, a target off the plate
            continue


def _score(source, world, frame, tally: _Tally, rng: np.random.Generator) -> None:
    from scipy.spatial.transform import Rotation

    from estimation.geometry.se3 import invert_pose, transform_points

    start, start_cpu = time.perf_counter(), time.process_time()
    prediction = source.predict(frame)
    tally.add("ms", 1e3 * (time.perf_counter() - start))
    tally.add("cpu_ms", 1e3 * (time.process_time() - start_cpu))

    depth_px = prediction.depth_m.shape[-2:]
    factor = frame.left.depth_m.shape[0] // depth_px[0]
    for i, pad in enumerate((frame.left, frame.right)):
        truth = pool_depth(pad.depth_m, factor)
        contact = truth > source.models.geometry.contact_threshold_m
        tally.depth_sum += 1e3 * float(np.abs(prediction.depth_m[i] - truth)[contact].sum())
        tally.depth_count += float(contact.sum())

    gripper_T_object = invert_pose(frame.world_T_gripper) @ frame.truth.world_T_object
    for points in source.points(frame, prediction):
        if len(points) > 800:
            points = points[rng.choice(len(points), 800, replace=False)]
        if len(points):
            object_points = transform_points(invert_pose(gripper_T_object), points)
            _, distance, _ = world.object.mesh.nearest.on_surface(object_points)
            tally.add("points_mm", 1e3 * distance)

    detected, touching = prediction.in_contact, frame.in_contact
    tally.tp += int(detected and touching)
    tally.fp += int(detected and not touching)
    tally.fn += int(touching and not detected)
    if frame.t == 0:
        return
    truth_T = frame.truth.in_hand_T
    translation_error = prediction.in_hand[:3] - truth_T[:3, 3]
    predicted_R = Rotation.from_rotvec(prediction.in_hand[3:]).as_matrix()
    rotation_error = Rotation.from_matrix(predicted_R.T @ truth_T[:3, :3]).magnitude()
    tally.add("translation_mm", 1e3 * np.linalg.norm(translation_error))
    tally.add("rotation_deg", np.rad2deg(rotation_error))
    error = prediction.grasp_wrench - frame.truth.grasp_wrench
    tally.add("force_n", np.linalg.norm(error[:3]))
    tally.add("torque_nmm", 1e3 * np.linalg.norm(error[3:]))


def evaluate_tactile(config: TactileEvalConfig, progress: bool = True) -> dict:
    """Runs the evaluation; returns ``{"config", "objects": {name: metrics}, "all", "goals"}``.

    Raises:
        estimation.tactile.models.TactileWeightsError: If the weights cannot be loaded.
    """
    import torch
    from tqdm import tqdm

    from tacgraph_gym.sim.world import TactileWorld, WorldConfig
    from tacgraph_gym.tactile.learned import LearnedSourceConfig, LearnedTactileSource
    from tacgraph_gym.tactile.sensors import SensorVariation, sensor_rng

    nominal = LearnedTactileSource(
        LearnedSourceConfig(weights=config.weights, marker_field=config.marker_field)
    )
    stream = STREAM_FRAMES if config.marker_field == "tracked" else 1
    threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    per_object, total = {}, _Tally()
    try:
        bar = tqdm(total=len(config.objects) * config.grasps, unit="grasp", disable=not progress)
        for name in config.objects:
            tally = _Tally()
            nominal_world = WorldConfig(object=name, pad_stream_frames=stream)
            # One world an object on the nominal pads; one a grasp where each has its sensors.
            shared = TactileWorld(nominal_world) if config.sensor_band is None else None
            try:
                for i in range(config.grasps):
                    source, world = nominal, shared
                    if world is None:
                        assert config.sensor_band is not None
                        pair = SensorVariation().draw_pair(
                            sensor_rng(config.seed + i), band=config.sensor_band
                        )
                        learned = dataclasses.replace(
                            nominal.config, pad=pair.left, right_pad=pair.right
                        )
                        source = LearnedTactileSource(learned, nominal.models)
                        world = TactileWorld(dataclasses.replace(
                            nominal_world, pad=pair.left, right_pad=pair.right, grasp=pair.grasp()
                        ))  # fmt: skip
                    try:
                        rng = np.random.default_rng([config.seed, i])
                        for frame in _frames(world, config.seed + i, rng):
                            _score(source, world, frame, tally, rng)
                    finally:
                        if world is not shared:
                            world.close()
                    bar.update()
            finally:
                if shared is not None:
                    shared.close()
            per_object[str(name)] = tally.summary()
            total.merge(tally)
        bar.close()
    finally:
        torch.set_num_threads(threads)
    overall = total.summary()
    goals = {
        metric: {
            "goal": bound,
            "kind": kind,
            "value": overall[metric],
            "met": overall[metric] is not None
            and bool(overall[metric] <= bound if kind == "max" else overall[metric] >= bound),
        }
        for metric, (bound, kind) in GOALS.items()
    }
    return {
        "config": {
            "objects": list(config.objects),
            "grasps": config.grasps,
            "seed": config.seed,
            "random_pokes": RANDOM_POKES,
            "threads": config.threads,
            "weights": config.weights or "shipped",
            "marker_field": config.marker_field,
            "sensor_band": None if config.sensor_band is None else list(config.sensor_band),
        },
        "objects": per_object,
        "all": overall,
        "goals": goals,
    }
