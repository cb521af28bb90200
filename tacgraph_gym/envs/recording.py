"""Episode recordings: one HDF5 file per episode, written in the loop, replayed without it.

``tacgraph evaluate --record DIR`` writes every episode it plays; ``tacgraph replay`` runs any
estimator on them again, importing no simulator. The format (``tacgraph-recording/1``, written
down in ``docs/recordings.md``) holds only arrays and JSON text, so a robot's own logs can be
written in it with h5py alone, and reading a file executes nothing. SI units; poses are 4×4
``a_T_b`` arrays; ``world`` is the environment's frame, ``gripper`` the gripper's.

```
/                      attrs: format, version, commit, date, machine, command,
                              episode (JSON: object, estimator, regime, tactile, policy,
                              seed, budget, clearance_mm, optionally rng_keys),
                              config (JSON)
/scene/object          vertices (V, 3) m object frame, faces (F, 3)
/scene/environment     vertices (V, 3) m world frame, faces (F, 3)
/steps/000, 001, ...   attrs: t, travel_m, gripper_gap_m
  world_T_gripper      (4, 4)
  vision_points_world  (M, 3) m, t = 0 of the vision regime only
  pads/left, pads/right
    rgb                (H, W, 3) uint8, the pad's image
    marker_rest_px     (K, 2) px (column, row), the markers at rest
    marker_shift_px    (K, 2) px, their displacement
    gripper_T_pad      (4, 4)
    depth_m            (H, W) m, the gel's indentation (optional: the simulator's truth)
    points_gripper     (N, 3) m, the contact pixels on the object (optional: likewise)
    stream_rgb         (S, H, W, 3) uint8, the images streamed before rgb during the poke
                       (optional: only from a world with pad_stream_frames > 1)
/sensors/left, /sensors/right
  rest_rgb             (H, W, 3) uint8, the pad's rest image, nothing touching (optional:
                       what the learned models subtract and the marker tracker starts from)
  poke                 attrs: tilt_rad, azimuth_rad, target_xy_m, force_threshold_n,
                              travel_limit_m (t > 0)
  truth                gripper_T_object_rest, world_T_object, in_hand_T, grasp_wrench (6,),
                       contact_point_world (3,), contact_force_world (3,) (the last two only
                       in contact)
  observation          the tactile source's output: world_T_gripper, points_gripper,
                       in_hand_T, grasp_wrench, vision_points_world (optional);
                       attrs: in_contact, gripper_gap_m
  estimate             the estimator's output in the loop (optional): gripper_T_object_rest,
                       world_T_object, contact_point_world, contact_force_world,
                       rest_covariance (each optional but the poses), particle_poses
                       (K, 4, 4), particle_costs (K,), particle_weights (K,); attrs: trusted, t
/insertion             attrs: success, max_force_n, depth_m (optional)
```
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from estimation.interface import Estimate, Observation, Particle
from tacgraph_gym.sim.frame import Frame, Truth
from tacgraph_gym.sim.insertion import InsertionResult
from tacgraph_gym.sim.pokes import Poke
from tacgraph_gym.tactile.pad import PadReading

__all__ = ["RECORDING_FORMAT", "RecordedStep", "Recording", "read_recording", "write_recording"]

#: The ``format`` attribute of a recording.
RECORDING_FORMAT = "tacgraph-recording/1"
#: The episode's names, as ``/`` holds them in its ``episode`` attribute.
EPISODE_KEYS = ("object", "estimator", "regime", "tactile", "policy", "seed", "budget",
                "clearance_mm")  # fmt: skip


@dataclass(frozen=True)
class RecordedStep:
    """One step of a recording.

    Attributes:
        frame: The pads' readings, the gripper's pose and the truth.
        observation: The tactile source's output: what the estimator was given.
        estimate: The estimator's output in the loop, or None where not recorded.
    """

    frame: Frame
    observation: Observation
    estimate: Estimate | None = None


@dataclass(frozen=True)
class Recording:
    """One episode, as :func:`read_recording` returns it and :func:`write_recording` takes it.

    Attributes:
        episode: ``object``, ``estimator``, ``regime``, ``tactile``, ``policy``, ``seed``,
            ``budget``, ``clearance_mm``; optionally ``rng_keys`` (how the evaluation keyed
            its generators: :data:`policies.evaluation.rngs.SHARED_KEYS`).
        object_mesh: The object, object frame, m.
        environment_mesh: The environment, world frame, m.
        steps: t = 0 (the grasp), then one per poke.
        insertion: The insertion's outcome, or None.
        provenance: ``version``, ``commit``, ``date``, ``machine``, ``command`` (text).
        config: The run's config, JSON-ready.
        rest_rgb: The (left, right) pads' (H, W, 3) uint8 rest images (nothing touching), as
            a robot takes them of its sensors; None where not recorded.
    """

    episode: dict[str, Any]
    object_mesh: trimesh.Trimesh
    environment_mesh: trimesh.Trimesh
    steps: tuple[RecordedStep, ...]
    insertion: InsertionResult | None = None
    provenance: dict[str, str] | None = None
    config: dict[str, Any] | None = None
    rest_rgb: tuple[np.ndarray, np.ndarray] | None = None


def write_recording(path: str | os.PathLike, recording: Recording) -> Path:
    """Writes ``recording`` to ``path`` (an ``.h5`` file), atomically.

    Raises:
        ValueError: For an episode without every key of ``EPISODE_KEYS``, or no steps.
    """
    import h5py

    missing = [key for key in EPISODE_KEYS if key not in recording.episode]
    if missing:
        raise ValueError(f"a recording's episode needs {', '.join(missing)}")
    if not recording.steps:
        raise ValueError("a recording needs at least the t = 0 step")
    path = Path(path)
    partial = path.with_name(f".{path.name}.partial")
    try:
        _write_file(h5py, partial, recording)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    os.replace(partial, path)
    return path


def _write_file(h5py: Any, partial: Path, recording: Recording) -> None:
    with h5py.File(partial, "w") as file:
        file.attrs["format"] = RECORDING_FORMAT
        for key, value in (recording.provenance or {}).items():
            file.attrs[key] = str(value)
        file.attrs["episode"] = json.dumps(recording.episode)
        file.attrs["config"] = json.dumps(recording.config or {})
        for name, mesh in (("object", recording.object_mesh),
                           ("environment", recording.environment_mesh)):  # fmt: skip
            group = file.create_group(f"scene/{name}")
            group["vertices"] = np.asarray(mesh.vertices, float)
            group["faces"] = np.asarray(mesh.faces, np.int64)
        for index, step in enumerate(recording.steps):
            _write_step(file.create_group(f"steps/{index:03d}"), step)
        if recording.rest_rgb is not None:
            for side, image in zip(("left", "right"), recording.rest_rgb, strict=True):
                file[f"sensors/{side}/rest_rgb"] = np.asarray(image, np.uint8)
        if recording.insertion is not None:
            group = file.create_group("insertion")
            group.attrs["success"] = bool(recording.insertion.success)
            group.attrs["max_force_n"] = float(recording.insertion.max_force_n)
            group.attrs["depth_m"] = float(recording.insertion.depth_m)


def _put(group: Any, name: str, value: np.ndarray | None) -> None:
    if value is not None:
        group[name] = np.asarray(value)


def _write_step(group: Any, step: RecordedStep) -> None:
    frame, observation, estimate = step.frame, step.observation, step.estimate
    group.attrs["t"] = int(frame.t)
    group.attrs["travel_m"] = float(frame.travel_m)
    group.attrs["gripper_gap_m"] = float(frame.gripper_gap_m)
    group["world_T_gripper"] = frame.world_T_gripper
    _put(group, "vision_points_world", frame.vision_points_world)
    for side in ("left", "right"):
        reading: PadReading = getattr(frame, side)
        pad = group.create_group(f"pads/{side}")
        for name in ("rgb", "marker_rest_px", "marker_shift_px", "gripper_T_pad", "depth_m",
                     "points_gripper"):  # fmt: skip
            _put(pad, name, getattr(reading, name))
        if reading.stream_rgb:
            _put(pad, "stream_rgb", np.stack(reading.stream_rgb))
    if frame.poke is not None:
        poke = group.create_group("poke")
        for name in ("tilt_rad", "azimuth_rad", "target_xy_m", "force_threshold_n",
                     "travel_limit_m"):  # fmt: skip
            poke.attrs[name] = np.asarray(getattr(frame.poke, name), float)
    truth = group.create_group("truth")
    for name in ("gripper_T_object_rest", "world_T_object", "in_hand_T", "grasp_wrench",
                 "contact_point_world", "contact_force_world"):  # fmt: skip
        _put(truth, name, getattr(frame.truth, name))
    seen = group.create_group("observation")
    for name in ("world_T_gripper", "points_gripper", "in_hand_T", "grasp_wrench",
                 "vision_points_world"):  # fmt: skip
        _put(seen, name, getattr(observation, name))
    seen.attrs["in_contact"] = bool(observation.in_contact)
    seen.attrs["gripper_gap_m"] = float(observation.gripper_gap_m)
    if estimate is not None:
        out = group.create_group("estimate")
        for name in ("gripper_T_object_rest", "world_T_object", "contact_point_world",
                     "contact_force_world", "rest_covariance"):  # fmt: skip
            _put(out, name, getattr(estimate, name))
        particles = estimate.particles
        out["particle_poses"] = np.array([p.gripper_T_object_rest for p in particles]).reshape(
            -1, 4, 4
        )
        out["particle_costs"] = np.array([p.cost for p in particles], float)
        out["particle_weights"] = np.array([p.weight for p in particles], float)
        out.attrs["trusted"] = bool(estimate.trusted)
        out.attrs["t"] = int(estimate.t)


def read_recording(path: str | os.PathLike) -> Recording:
    """The recording in ``path``: arrays and JSON text only, nothing executed.

    Raises:
        FileNotFoundError: For a missing file.
        ValueError: For a file that is not a recording, or one missing a required part
            (naming the file and the part).
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no recording {path}")
    try:
        with h5py.File(path, "r") as file:
            if file.attrs.get("format") != RECORDING_FORMAT:
                raise ValueError(f"not a {RECORDING_FORMAT} file")
            episode = json.loads(file.attrs["episode"])
            if not isinstance(episode, dict):
                raise ValueError("its episode attribute is not a JSON object")
            missing = [key for key in EPISODE_KEYS if key not in episode]
            if missing:
                raise ValueError(f"its episode attribute lacks {', '.join(missing)}")
            meshes = [
                trimesh.Trimesh(
                    np.asarray(file[f"scene/{name}/vertices"], float),
                    np.asarray(file[f"scene/{name}/faces"], np.int64),
                    process=False,
                )
                for name in ("object", "environment")
            ]
            steps = tuple(
                sorted(
                    (_read_step(group) for group in file["steps"].values()),
                    key=lambda step: step.frame.t,
                )
            )
            if [step.frame.t for step in steps] != list(range(len(steps))) or not steps:
                raise ValueError(
                    "its steps must be t = 0, 1, 2, ... (the grasp, then one per poke), got "
                    f"{[step.frame.t for step in steps]}"
                )
            insertion = None
            if "insertion" in file:
                attrs = file["insertion"].attrs
                insertion = InsertionResult(
                    bool(attrs["success"]), float(attrs["max_force_n"]), float(attrs["depth_m"])
                )
            provenance = {
                key: str(file.attrs[key])
                for key in ("version", "commit", "date", "machine", "command")
                if key in file.attrs
            }
            config = json.loads(file.attrs.get("config", "{}"))
            rest_rgb = None
            if "sensors" in file:
                left, right = (np.asarray(file[f"sensors/{side}/rest_rgb"], np.uint8)
                               for side in ("left", "right"))  # fmt: skip
                if left.ndim != 3 or left.shape[2] != 3 or left.shape != right.shape:
                    raise ValueError(
                        f"its sensors' rest images must be two (H, W, 3) images, got "
                        f"{left.shape} and {right.shape}"
                    )
                rest_rgb = (left, right)
    except (OSError, KeyError, ValueError, TypeError, json.JSONDecodeError) as error:
        raise ValueError(f"{path} is not a readable recording: {error}") from error
    return Recording(episode, meshes[0], meshes[1], steps, insertion, provenance, config, rest_rgb)


def _get(group: Any, name: str) -> np.ndarray | None:
    return np.asarray(group[name]) if name in group else None


def _read_step(group: Any) -> RecordedStep:
    pads = {}
    for side in ("left", "right"):
        pad = group[f"pads/{side}"]
        rgb = np.asarray(pad["rgb"], np.uint8)
        depth = _get(pad, "depth_m")
        points = _get(pad, "points_gripper")
        stream = _get(pad, "stream_rgb")
        pads[side] = PadReading(
            rgb=rgb,
            depth_m=np.zeros(rgb.shape[:2]) if depth is None else depth,
            marker_rest_px=np.asarray(pad["marker_rest_px"], float),
            marker_shift_px=np.asarray(pad["marker_shift_px"], float),
            points_gripper=np.zeros((0, 3)) if points is None else points,
            gripper_T_pad=np.asarray(pad["gripper_T_pad"], float),
            stream_rgb=() if stream is None else tuple(np.asarray(stream, np.uint8)),
        )
    truth_group = group["truth"]
    truth = Truth(
        gripper_T_object_rest=np.asarray(truth_group["gripper_T_object_rest"]),
        world_T_object=np.asarray(truth_group["world_T_object"]),
        in_hand_T=np.asarray(truth_group["in_hand_T"]),
        contact_point_world=_get(truth_group, "contact_point_world"),
        contact_force_world=_get(truth_group, "contact_force_world"),
        grasp_wrench=np.asarray(truth_group["grasp_wrench"]),
    )
    poke = None
    if "poke" in group:
        attrs = group["poke"].attrs
        poke = Poke(
            tilt_rad=float(attrs["tilt_rad"]),
            azimuth_rad=float(attrs["azimuth_rad"]),
            target_xy_m=tuple(float(v) for v in attrs["target_xy_m"]),  # type: ignore[arg-type]
            force_threshold_n=float(attrs["force_threshold_n"]),
            travel_limit_m=float(attrs["travel_limit_m"]),
        )
    frame = Frame(
        t=int(group.attrs["t"]),
        world_T_gripper=np.asarray(group["world_T_gripper"]),
        left=pads["left"],
        right=pads["right"],
        vision_points_world=_get(group, "vision_points_world"),
        truth=truth,
        poke=poke,
        travel_m=float(group.attrs.get("travel_m", 0.0)),
        gripper_gap_m=float(group.attrs["gripper_gap_m"]),
    )
    seen = group["observation"]
    observation = Observation(
        world_T_gripper=np.asarray(seen["world_T_gripper"]),
        points_gripper=np.asarray(seen["points_gripper"]),
        in_hand_T=np.asarray(seen["in_hand_T"]),
        grasp_wrench=np.asarray(seen["grasp_wrench"]),
        in_contact=bool(seen.attrs["in_contact"]),
        gripper_gap_m=float(seen.attrs["gripper_gap_m"]),
        vision_points_world=_get(seen, "vision_points_world"),
    )
    estimate = None
    if "estimate" in group:
        out = group["estimate"]
        names = ("particle_poses", "particle_costs", "particle_weights")
        poses, costs, weights = (np.asarray(out[name]) for name in names)
        estimate = Estimate(
            gripper_T_object_rest=np.asarray(out["gripper_T_object_rest"]),
            world_T_object=np.asarray(out["world_T_object"]),
            contact_point_world=_get(out, "contact_point_world"),
            contact_force_world=_get(out, "contact_force_world"),
            rest_covariance=_get(out, "rest_covariance"),
            particles=tuple(
                Particle(pose, float(cost), float(weight))
                for pose, cost, weight in zip(poses, costs, weights, strict=True)
            ),
            trusted=bool(out.attrs["trusted"]),
            t=int(out.attrs["t"]),
        )
    return RecordedStep(frame, observation, estimate)
