"""``tacgraph make-tactile-data``: labelled pad readings for the tactile models (paper V-B).

Samples are collected the way the paper collected its real ones, in groups of one random
grasp of a train object each:

- **rest** (1 per grasp): the grasp itself; depth labels from the known geometry
  (``PadReading.depth_m``), no displacement, no wrench, no contact.
- **poke** (``pokes_per_grasp``): a random guarded poke into the environment (random tilt,
  azimuth, target and force threshold); displacement and wrench labels from the simulator's
  ``truth.in_hand_T`` and ``truth.grasp_wrench`` (the paper's environment F/T sensor).
- **delta** (``deltas_per_grasp``): the object held fixed while the gripper makes a small
  random delta motion (Kim and Rodriguez): the pads rendered at the displaced pose, labelled
  with that displacement and the spring's equilibrium wrench for it (what an F/T sensor under
  the fixture would read). These cover displacements the pokes rarely make.

What the marker models read is chosen by ``marker_field``: ``"renderer"`` stores the
renderer's true marker displacements; ``"tracked"`` stores the field that
:class:`~tacgraph_gym.tactile.markers.MarkerTracker` measures from the images alone, followed
through ``stream_frames`` images along each poke's and each delta motion's in-hand motion
(the truth is kept beside it as ``marker_truth_px``, and ``marker_found`` says which dots were
measured). With ``sensors="varied"`` each shard is seen by its own pair of sensors, drawn by
:class:`~tacgraph_gym.tactile.sensors.SensorVariation` in ``sensor_band`` (LEDs, gel
thickness and stiffness, marker print, camera pose and focus, vignetting, noise); the shard
stores both pads' no-contact images as its ``background`` (2, h, w, 3).

Storage per sample (both pads, images pooled by ``PadGeometry.pool``): ``rgb`` (2, h, w, 3)
uint8, ``depth_mm`` (2, h, w) float16, ``marker_shift_px`` (2, M, 2) float32 native px,
``gap_m``, ``in_hand`` (6,) ``[t m, rotation vector rad]`` and ``wrench`` (6,) ``[N, N·m]``
(gripper frame), ``in_contact``, ``kind`` (0 rest, 1 poke, 2 delta), ``object_index``,
``group`` (one id per grasp, so a validation split never shares a grasp with training). About
45 kB a sample before compression.

Shards of ``shard_size`` samples are written atomically as ``shard_NNNNN.npz``; a rerun skips
the complete ones (resumable after a kill). Shard ``i`` draws everything from
``numpy.random.default_rng([seed, i])`` in worlds opened for it alone, and its file's bytes
depend on its arrays alone (:func:`estimation.cache.npz_bytes`), so the data set is the same,
byte for byte, whichever shards a run happened to write, in whatever order, on whichever
machine (given the same numpy and zlib): shards run as independent tasks on any ``backend``
with a ``map`` (such as :class:`policies.distributed.tasks.Backend`, on a process pool or
Ray).
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import zipfile
from collections.abc import Callable, Generator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import trimesh

from estimation.cache import atomic_write, npz_bytes
from estimation.config_checks import check_fields
from estimation.geometry.se3 import pose_from_rotvec, pose_to_rotvec
from estimation.tactile.inputs import PadGeometry, pool_depth, pool_rgb
from estimation.tactile.training import SAMPLE_FIELDS
from estimation.validate import (
    check_choice,
    check_int,
    check_number,
    check_output_dir,
    check_positive_int,
)
from tacgraph_gym.sim.frame import Frame
from tacgraph_gym.sim.grasp_spring import ElasticGrasp
from tacgraph_gym.sim.objects import TRAIN_OBJECTS
from tacgraph_gym.sim.pokes import Poke
from tacgraph_gym.tactile.markers import (
    MARKER_FIELDS,
    STREAM_FRAMES,
    MarkerTracker,
    MarkerTrackerConfig,
    rest_markers,
)
from tacgraph_gym.tactile.pad import GelPadConfig, PadReading, PadRenderer, with_pad_stream
from tacgraph_gym.tactile.sensors import TRAINING_BAND, SensorPair, SensorVariation, sensor_rng

if TYPE_CHECKING:
    from tacgraph_gym.sim.world import TactileWorld

__all__ = [
    "KINDS",
    "SENSORS",
    "TactileDataConfig",
    "make_shard",
    "make_tactile_data",
    "pad_geometry",
    "pad_trackers",
    "shard_sensors",
]

#: Sample kinds, by their code in ``kind``.
KINDS = ("rest", "poke", "delta")
#: Seeds a shard's stream of streamed-image noise with ``[seed, index, STREAM_NOISE_TAG]``.
STREAM_NOISE_TAG = 3
#: Who sees the data: the default pad, a sensor pair drawn per shard, or one drawn pair.
SENSORS = ("nominal", "varied", "one")
_FIELDS = SAMPLE_FIELDS


@dataclass(frozen=True)
class TactileDataConfig:
    """One data set.

    Attributes:
        objects: Object names (or mesh paths) to grasp, one drawn uniformly per grasp.
        samples: Total number of samples.
        seed: Seeds every shard (see the module docstring).
        shard_size: Samples per shard file.
        pokes_per_grasp: Random pokes after each grasp.
        deltas_per_grasp: Random delta motions rendered after each grasp.
        max_translation_m: (x, y, z) largest delta-motion translation, gripper frame.
        max_rotation_rad: (x, y, z) largest delta-motion rotation vector, gripper frame.
        force_range_n: The pokes' force thresholds are drawn uniformly from this range.
        end_in_pad_probability: Share of the delta motions rendered with the grasp slid along
            the object's axis so that one of its ends lies inside the pads (a contact patch
            that stops inside the pad, as near an object's end). Valid for objects of
            constant cross-section along z, as the three train objects are; 0 draws nothing
            extra, so data made without it is unchanged.
        marker_field: ``"renderer"`` (the true marker field) or ``"tracked"`` (measured from
            the images; see the module docstring).
        stream_frames: Images per poke and per delta motion that the tracker follows, the
            last included (``WorldConfig.pad_stream_frames``); used with ``"tracked"``.
        sensors: ``"nominal"`` (every shard sees the default pad), ``"varied"`` (each shard
            its own drawn pair) or ``"one"`` (one pair drawn from ``seed`` sees every shard: a
            user's own sensor, e.g. the presses ``tacgraph calibrate-tactile`` fits).
        sensor_band: The variation's band (``SensorVariation.draw``) with ``"varied"``.
        variation: How far sensors spread with ``"varied"``.
    """

    objects: tuple[str, ...] = TRAIN_OBJECTS
    samples: int = 6000
    seed: int = 0
    shard_size: int = 240
    pokes_per_grasp: int = 2
    deltas_per_grasp: int = 3
    max_translation_m: tuple[float, float, float] = (0.002, 0.0008, 0.002)
    max_rotation_rad: tuple[float, float, float] = (0.07, 0.17, 0.07)
    force_range_n: tuple[float, float] = (0.5, 5.0)
    end_in_pad_probability: float = 0.0
    marker_field: str = "renderer"
    stream_frames: int = STREAM_FRAMES
    sensors: str = "nominal"
    sensor_band: tuple[float, float] = TRAINING_BAND
    variation: SensorVariation = SensorVariation()

    def __post_init__(self) -> None:
        check_fields(  # every field's type (estimation.config_checks)
            self,
            positive=("stream_frames",),
            non_negative=("sensor_band",),
            ordered=("sensor_band",),
        )
        check_choice("--marker-field", self.marker_field, MARKER_FIELDS)
        check_choice("--sensors", self.sensors, SENSORS)
        if not self.objects:
            raise ValueError("--objects must name at least one object")
        for name in ("samples", "shard_size"):
            check_positive_int(f"--{name.replace('_', '-')}", getattr(self, name))
        for name in ("pokes_per_grasp", "deltas_per_grasp"):
            check_int(f"--{name.replace('_', '-')}", getattr(self, name), minimum=0)
        check_number("--end-in-pad", self.end_in_pad_probability, minimum=0.0, maximum=1.0)
        low, high = self.force_range_n
        if not 0 < low <= high:
            raise ValueError(f"force_range_n must be 0 < low <= high, got {self.force_range_n}")

    @property
    def shards(self) -> int:
        """How many shard files the data set has."""
        return math.ceil(self.samples / self.shard_size)

    def shard_samples(self, index: int) -> int:
        """How many samples shard ``index`` holds (the last may be short)."""
        return min(self.shard_size, self.samples - index * self.shard_size)


def pad_geometry(pad: GelPadConfig | None = None, pool: int = 2) -> PadGeometry:
    """The :class:`PadGeometry` of a renderer's pad config (default ``GelPadConfig()``)."""
    pad = GelPadConfig() if pad is None else pad
    return PadGeometry(
        resolution_px=pad.resolution_px,
        size_m=pad.size_m,
        marker_grid=pad.marker_grid,
        marker_spacing_scale=pad.marker_spacing_scale,
        pool=pool,
        contact_threshold_m=pad.contact_threshold_m,
    )


class _Collector:
    """The open worlds (one per object) and the per-sample arrays of one shard."""

    def __init__(
        self,
        config: TactileDataConfig,
        geometry: PadGeometry,
        sensors: SensorPair,
        stream_rng: np.random.Generator | None = None,
    ):
        self.config = config
        self.geometry = geometry
        self.sensors = sensors
        # The delta motions' streamed images draw their noise from a stream of their own, so
        # a shard's samples are the same whatever ``stream_frames`` is.
        self.stream_rng = stream_rng or np.random.default_rng()
        self.worlds: dict[str, TactileWorld] = {}
        self.renderers: dict[str, PadRenderer] = {}
        self.rows: list[dict[str, np.ndarray | bool]] = []
        self.trackers: tuple[MarkerTracker, MarkerTracker] | None = None
        if config.marker_field == "tracked":
            self.trackers = pad_trackers(sensors)

    def world(self, name: str) -> TactileWorld:
        """The open world of object ``name``, opened on first use."""
        if name not in self.worlds:
            from tacgraph_gym.sim.world import TactileWorld, WorldConfig  # PyBullet loads here

            cfg = self.config
            world = TactileWorld(
                WorldConfig(
                    object=name,
                    pad=self.sensors.left,
                    right_pad=self.sensors.right,
                    grasp=self.sensors.grasp(),
                    pad_stream_frames=cfg.stream_frames if cfg.marker_field == "tracked" else 1,
                )
            )
            self.worlds[name] = world
            self.renderers[name] = PadRenderer(
                world.object.mesh, world.config.pad, world.config.right_pad
            )
        return self.worlds[name]

    def marker_fields(self, left: PadReading, right: PadReading) -> dict[str, np.ndarray]:
        """What the models read of the markers, and with ``"tracked"`` the truth beside it."""
        truth = np.stack([left.marker_shift_px, right.marker_shift_px]).astype(np.float32)
        if self.trackers is None:
            return {"marker_shift_px": truth}
        tracked = [
            tracker.track((*reading.stream_rgb, reading.rgb))
            for tracker, reading in zip(self.trackers, (left, right), strict=True)
        ]
        return {
            "marker_shift_px": np.stack([t.shift_px for t in tracked]).astype(np.float32),
            "marker_truth_px": truth,
            "marker_found": np.stack([t.found for t in tracked]),
        }

    def close(self) -> None:
        """Closes every world."""
        for world in self.worlds.values():
            world.close()

    def add(
        self,
        left: PadReading,
        right: PadReading,
        gap_m: float,
        in_hand_T: np.ndarray,
        wrench: np.ndarray,
        contact: bool,
        kind: str,
        obj: int,
        group: int,
    ) -> None:
        """Appends one sample: both pads' readings and their labels (see the module docstring)."""
        rotvec, translation = pose_to_rotvec(in_hand_T)
        pool = self.geometry.pool
        self.rows.append(
            {
                "rgb": pool_rgb(np.stack([left.rgb, right.rgb]), pool),
                "depth_mm": (
                    1e3 * pool_depth(np.stack([left.depth_m, right.depth_m]), pool)
                ).astype(np.float16),
                **self.marker_fields(left, right),
                "gap_m": np.float32(gap_m),
                "in_hand": np.concatenate([translation, rotvec]).astype(np.float32),
                "wrench": np.asarray(wrench, dtype=np.float32),
                "in_contact": bool(contact),
                "kind": np.uint8(KINDS.index(kind)),
                "object_index": np.uint8(obj),
                "group": np.int32(group),
            }
        )

    def add_frame(self, frame: Frame, kind: str, obj: int, group: int) -> None:
        """Appends one simulated frame, labelled with its truth."""
        self.add(
            frame.left,
            frame.right,
            frame.gripper_gap_m,
            frame.truth.in_hand_T,
            frame.truth.grasp_wrench,
            frame.in_contact,
            kind,
            obj,
            group,
        )

    def grasp_group(self, rng: np.random.Generator, group: int) -> None:
        """One random grasp: its rest sample, random pokes, random delta motions."""
        cfg = self.config
        obj = int(rng.integers(len(cfg.objects)))
        name = cfg.objects[obj]
        world = self.world(name)
        rest = world.reset(seed=int(rng.integers(2**31)))
        self.add_frame(rest, "rest", obj, group)
        for _ in range(cfg.pokes_per_grasp):
            poke = Poke.random(rng, cfg.force_range_n)
            try:
                frame = world.poke(poke)
            except (RuntimeError, ValueError):  # a start pose that touches, a target off the plate
                continue
            self.add_frame(frame, "poke", obj, group)
        renderer, spring = self.renderers[name], ElasticGrasp(world.config.grasp)
        grasp_T_rest = rest.truth.gripper_T_object_rest
        for _ in range(cfg.deltas_per_grasp):
            gripper_T_rest = grasp_T_rest
            if cfg.end_in_pad_probability > 0 and rng.uniform() < cfg.end_in_pad_probability:
                gripper_T_rest = _slide_to_end(grasp_T_rest, world.object.mesh.bounds, rng)
            # A scale drawn first keeps small displacements as common as large ones.
            scale = rng.uniform()
            rotvec = scale * rng.uniform(-1, 1, 3) * np.asarray(cfg.max_rotation_rad)
            shift = scale * rng.uniform(-1, 1, 3) * np.asarray(cfg.max_translation_m)
            in_hand_T = pose_from_rotvec(rotvec, shift)
            gripper_T_object = in_hand_T @ gripper_T_rest
            left, right = renderer.render(gripper_T_object, in_hand_T, rest.gripper_gap_m, rng)
            if self.trackers is not None and cfg.stream_frames > 1:
                left, right = with_pad_stream(
                    renderer,
                    left,
                    right,
                    in_hand_T,
                    gripper_T_rest,
                    rest.gripper_gap_m,
                    cfg.stream_frames,
                    self.stream_rng,
                )
            still = (np.zeros(3), np.zeros(3))
            state = spring.state(
                np.eye(4), gripper_T_object, gripper_T_rest, np.zeros(3), still, still
            )
            self.add(
                left,
                right,
                rest.gripper_gap_m,
                in_hand_T,
                state.grasp_wrench,
                True,
                "delta",
                obj,
                group,
            )


def _slide_to_end(
    gripper_T_rest: np.ndarray, bounds: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """The rest pose slid along the object's z axis until one of its ends is under the pads.

    The lower or upper end (object z ``bounds[0, 2]`` or ``bounds[1, 2]``) ends up between
    6 mm short of and 10 mm past the grasp centre, i.e. inside the 24 mm long pads.
    """
    center_z = (np.linalg.inv(gripper_T_rest) @ np.array([0.0, 0.0, 0.0, 1.0]))[2]
    past_m = rng.uniform(-0.006, 0.010)
    upper = rng.uniform() < 0.5
    target_z = bounds[1, 2] - past_m if upper else bounds[0, 2] + past_m
    slid = gripper_T_rest.copy()
    slid[:3, 3] += (center_z - target_z) * gripper_T_rest[:3, 2]
    return slid


def pad_trackers(sensors: SensorPair) -> tuple[MarkerTracker, MarkerTracker]:
    """One tracker per pad, on the markers of its sensor's rest image."""
    renderer = PadRenderer(trimesh.creation.box((0.01, 0.01, 0.01)), sensors.left, sensors.right)
    trackers = []
    for side, pad in zip(("left", "right"), (sensors.left, sensors.right), strict=True):
        config = MarkerTrackerConfig.for_pad(pad.marker_radius_px)
        rest = rest_markers(renderer.background_rgb(side), pad.marker_grid, config)
        trackers.append(MarkerTracker(rest, pad.marker_grid, config))
    return trackers[0], trackers[1]


def shard_sensors(config: TactileDataConfig, index: int) -> SensorPair:
    """The sensors that see shard ``index``: the default pad, or a pair drawn for it."""
    if config.sensors == "nominal":
        return SensorPair(GelPadConfig(), GelPadConfig(), 1.0)
    if config.sensors == "one":
        return config.variation.draw_pair(sensor_rng(config.seed), band=config.sensor_band)
    rng = np.random.default_rng([config.seed, index, 24])  # (the shipped data's draws)
    return config.variation.draw_pair(rng, band=config.sensor_band)


def _shard_path(out: Path, index: int) -> Path:
    return out / f"shard_{index:05d}.npz"


def _shard_complete(path: Path, expected: int) -> bool:
    try:
        with np.load(path) as shard:
            return all(name in shard for name in _FIELDS) and len(shard["kind"]) == expected
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):
        return False  # cut short by a kill, or damaged: made again


def _write(data: bytes, handle: Any) -> None:
    handle.write(data)


class TaskRunner(Protocol):
    """Runs a function over items, yielding ``(index, result)`` as each ends."""

    def map(
        self, function: Callable[[int], bytes], items: Sequence[int]
    ) -> Generator[tuple[int, bytes], None, None]:
        """See :meth:`policies.distributed.tasks.Backend.map`."""
        ...


def make_shard(config: TactileDataConfig, index: int) -> bytes:
    """Shard ``index`` of the data set, as the bytes of its ``.npz`` file.

    Its worlds are opened for it and closed after it, so it depends on nothing but
    ``config`` and ``index``.
    """
    geometry = pad_geometry()
    sensors = shard_sensors(config, index)
    collector = _Collector(
        config, geometry, sensors, np.random.default_rng([config.seed, index, STREAM_NOISE_TAG])
    )
    try:
        rng = np.random.default_rng([config.seed, index])
        group = index * 10_000
        expected = config.shard_samples(index)
        while len(collector.rows) < expected:
            collector.grasp_group(rng, group)
            group += 1
        rows = collector.rows[:expected]
        renderer = next(iter(collector.renderers.values()))
        arrays: dict[str, Any] = {name: np.stack([row[name] for row in rows]) for name in rows[0]}
        if config.sensors == "nominal":
            arrays["background"] = pool_rgb(renderer.background_rgb("left"), geometry.pool)
        else:
            pair = np.stack([renderer.background_rgb(side) for side in ("left", "right")])
            arrays["background"] = pool_rgb(pair, geometry.pool)
        arrays["objects"] = np.array([str(name) for name in config.objects])
    finally:
        collector.close()
    return npz_bytes(arrays)


def make_tactile_data(
    config: TactileDataConfig,
    out: Path,
    progress: bool = True,
    backend: TaskRunner | None = None,
) -> list[Path]:
    """Writes (or completes) the data set in ``out``; returns the shard paths.

    Args:
        config: The data set.
        out: Its folder: a new one, or one holding a part of this data set (resumed).
        progress: Show a tqdm bar over samples (it moves a shard at a time).
        backend: Where the shards are made (anything with
            :meth:`~policies.distributed.tasks.Backend.map`); None: one after another here.
            The driver writes every file, so the workers need no shared disk.

    Raises:
        ValueError: If ``out`` holds a data set made with another config.
    """
    from tqdm import tqdm

    out = check_output_dir("--out", out)
    geometry = pad_geometry()
    manifest = {"config": asdict(config), "geometry": asdict(geometry)}
    manifest = json.loads(json.dumps(manifest))  # tuples as lists, as read back
    manifest_path = out / "manifest.json"
    if manifest_path.exists():
        existing = json.loads(manifest_path.read_text())
        # A config field added after the data was made reads as its default.
        defaults = json.loads(json.dumps(asdict(TactileDataConfig())))
        existing["config"] = {**defaults, **existing.get("config", {})}
        if existing != manifest:
            raise ValueError(
                f"{out} holds a tactile data set made with another config "
                f"({manifest_path}); use a new --out folder"
            )
    else:
        atomic_write(manifest_path, lambda h: h.write(json.dumps(manifest, indent=1)), binary=False)

    paths = [_shard_path(out, i) for i in range(config.shards)]
    todo = [i for i, path in enumerate(paths) if not _shard_complete(path, config.shard_samples(i))]
    done = config.samples - sum(config.shard_samples(i) for i in todo)
    make = functools.partial(make_shard, config)
    with tqdm(total=config.samples, initial=done, unit="sample", disable=not progress) as bar:
        finished: Generator[tuple[int, bytes], None, None]
        if backend is None:
            finished = ((position, make(index)) for position, index in enumerate(todo))
        else:
            finished = backend.map(make, todo)
        with contextlib.closing(finished):  # an error here cancels the shards under way
            for position, data in finished:
                index = todo[position]
                atomic_write(paths[index], functools.partial(_write, data))
                bar.update(config.shard_samples(index))
    return paths
