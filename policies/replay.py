"""``tacgraph replay``: estimators run on recorded episodes, with no simulator.

Each recording (:mod:`tacgraph_gym.envs.recording`, from ``tacgraph evaluate --record`` or
written from a robot's logs) is replayed with each estimator asked for. Its tactile inputs are
either the recorded ones (``recorded``: the observations the loop's tactile source gave) or
made again from the recorded pad images (``learned``: the learned models on the RGB images and
marker fields). The estimator is reset with the t = 0 observation and updated with each later
one, and scored against the recorded truth, as the loop scores it. The generators are keyed as
the evaluation keys them (:func:`policies.evaluation.runner.episode_rngs`), so the recorded
estimator on the recorded inputs gives the recorded estimates, bit for bit.

There is no simulator to insert with: an episode's ``inserted`` is the recorded insertion's
outcome where its final rest-pose estimate is the recorded one exactly, and None (not known)
otherwise. Nothing here imports PyBullet.
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from estimation.interface import Estimate, Scene
from estimation.registry import ESTIMATORS
from estimation.validate import check_choice
from policies.evaluation.config import EvaluationConfig
from policies.evaluation.results import EpisodeResult, EvaluationResult, StepResult
from policies.evaluation.rngs import SHARED_KEYS, episode_rngs
from policies.stamp import Stamp
from tacgraph_gym.envs.recording import Recording, read_recording
from tacgraph_gym.envs.scoring import EpisodeStep, StepScorer
from tacgraph_gym.tactile.markers import MARKER_FIELDS
from tacgraph_gym.tactile.oracle import OracleNoiseConfig
from tacgraph_gym.tactile.source import TactileSource

__all__ = ["REPLAY_TACTILE", "replay", "replay_episode"]

#: Where a replay's tactile inputs come from.
REPLAY_TACTILE = ("recorded", "learned")


def _sensor_fields(recording: Recording, marker_field: str | None = None) -> dict[str, Any]:
    """The recorded run's learned-source sensors: its ``sensor_band`` and ``marker_field``.

    Empty for a run on the default pads and the renderer's markers, or a recording without a
    run config (one written by hand). ``marker_field`` overrides the run's.
    """
    config = recording.config or {}
    fields: dict[str, Any] = {}
    if config.get("sensor_band") is not None:
        fields["sensor_band"] = tuple(float(b) for b in config["sensor_band"])
    field = marker_field or str(config.get("marker_field", "renderer"))
    if field != "renderer":
        fields["marker_field"] = field
    return fields


def _learned_source(recording: Recording, marker_field: str | None = None) -> TactileSource:
    """The learned source the recorded run's sensors call for.

    That is the grasp's own pair, with the recorded rest images where the recording has them
    (a robot's log).
    """
    config = EvaluationConfig(
        objects=(str(recording.episode["object"]),),
        tactile="learned",
        check_files=False,
        **_sensor_fields(recording, marker_field),
    )
    seed = int(recording.episode["seed"])
    return config.tactile_source(config.sensors(seed), recording.rest_rgb)


def replay_episode(
    recording: Recording, estimator: str, tactile: str, marker_field: str | None = None
) -> EpisodeResult:
    """One recording replayed with ``estimator`` on ``tactile`` inputs (module docstring).

    ``marker_field`` (``"renderer"``: the recorded fields; ``"tracked"``: tracked from the
    recorded images) overrides the recorded run's, for the learned source.

    Raises:
        ValueError: For an unknown estimator or tactile choice.
    """
    check_choice("estimator", estimator, ESTIMATORS)
    check_choice("tactile", tactile, REPLAY_TACTILE)
    if marker_field is not None:
        check_choice("marker_field", marker_field, MARKER_FIELDS)
    start = time.perf_counter()
    names = recording.episode
    source_name = names["tactile"] if tactile == "recorded" else tactile
    keyed_by_policy = None if names.get("rng_keys") == SHARED_KEYS else names["policy"]
    sensor_rng, estimator_rng = episode_rngs(
        int(names["seed"]), names["object"], estimator, names["regime"], source_name,
        keyed_by_policy,
    )  # fmt: skip
    source = None
    if tactile == "learned":
        source = _learned_source(recording, marker_field)
    scene = Scene(recording.object_mesh, recording.environment_mesh)
    scorer = StepScorer(recording.object_mesh)
    model = ESTIMATORS[estimator].build(estimator)
    steps: list[StepResult] = []
    estimate: Estimate | None = None
    for recorded in recording.steps:
        observation = (
            recorded.observation if source is None else source.observe(recorded.frame, sensor_rng)
        )
        began = time.perf_counter()
        if estimate is None:
            estimate = model.reset(scene, observation, estimator_rng)
        else:
            estimate = model.update(observation)
        update_ms = 1e3 * (time.perf_counter() - began)
        steps.append(StepResult.of(EpisodeStep(recorded.frame, observation, estimate, update_ms,
                                               scorer)))  # fmt: skip
    assert estimate is not None
    last = recording.steps[-1].estimate
    same = last is not None and np.array_equal(
        last.gripper_T_object_rest, estimate.gripper_T_object_rest
    )
    insertion = recording.insertion
    return EpisodeResult(
        object=names["object"],
        estimator=estimator,
        regime=names["regime"],
        tactile=source_name,
        policy=names["policy"],
        seed=int(names["seed"]),
        budget=int(names["budget"]),
        clearance_mm=float(names["clearance_mm"]),
        steps=tuple(steps),
        final_add_mm=steps[-1].add_mm,
        inserted=insertion.success if (same and insertion is not None) else None,
        pokes=tuple(s.frame.poke for s in recording.steps[1:] if s.frame.poke is not None),
        insertion_max_force_n=insertion.max_force_n if same and insertion else float("nan"),
        insertion_depth_m=insertion.depth_m if same and insertion else float("nan"),
        wall_s=time.perf_counter() - start,
    )


def replay(
    files: Sequence[str | os.PathLike],
    estimators: Sequence[str],
    tactile: str = "recorded",
    command: str | None = None,
    marker_field: str | None = None,
) -> EvaluationResult:
    """Every recording replayed with every estimator, as one evaluation result.

    ``marker_field`` overrides the recorded runs' for ``tactile="learned"``
    (:func:`replay_episode`).

    The result's config lists the recordings' objects, regimes, policies, budgets, clearances
    and seeds; they must make one seed range (as ``tacgraph report`` requires) and share one
    tactile source.

    Raises:
        FileNotFoundError, ValueError: For a file that is not a recording, an unknown
            estimator, or recordings that do not make one run.
    """
    if not files:
        raise ValueError("give at least one recording (.h5)")
    if not estimators:
        raise ValueError("give at least one estimator (--estimators)")
    for name in estimators:
        check_choice("estimator", name, ESTIMATORS)
    check_choice("tactile", tactile, REPLAY_TACTILE)
    if marker_field is not None:
        check_choice("marker_field", marker_field, MARKER_FIELDS)
        if tactile != "learned":
            raise ValueError("--marker-field chooses the learned models' markers: use it with "
                             "--tactile learned")  # fmt: skip
    stamp = Stamp.collect(command)
    start = time.perf_counter()
    recordings = [read_recording(Path(path)) for path in files]
    config = _config(recordings, estimators, tactile, marker_field)  # checks before replays
    if config.marker_field == "tracked" and any(
        not step.frame.left.stream_rgb for r in recordings for step in r.steps[1:]
    ):
        warnings.warn(
            "tracking markers in recordings without the pads' streamed frames: each poke is "
            "tracked from the rest image alone, which mismatches dots under shears near a "
            "marker pitch (record with a world of pad_stream_frames >= 3)",
            stacklevel=2,
        )
    episodes = [
        replay_episode(recording, name, tactile, marker_field)
        for recording in recordings
        for name in estimators
    ]
    sources = tuple(
        Stamp(**{key: (r.provenance or {}).get(key, "unknown") for key in _STAMP_KEYS})
        for r in recordings
    )
    return EvaluationResult(config, tuple(episodes), time.perf_counter() - start, stamp, sources)


_STAMP_KEYS = ("command", "version", "commit", "date", "machine")


def _config(
    recordings: Sequence[Recording],
    estimators: Sequence[str],
    tactile: str,
    marker_field: str | None = None,
) -> EvaluationConfig:
    """The replay's config, from the recordings; ValueError where they do not make one run."""
    names = [recording.episode for recording in recordings]
    keys = [(n["object"], n["regime"], n["policy"], n["budget"], n["clearance_mm"], n["seed"])
            for n in names]  # fmt: skip
    if len(set(keys)) < len(keys):
        raise ValueError("a recording is given twice (the same episode twice): give it once")
    sources = {n["tactile"] for n in names}
    if len(sources) > 1 and tactile == "recorded":
        raise ValueError(f"the recordings' tactile sources differ: {', '.join(sorted(sources))}")
    seeds = sorted({int(n["seed"]) for n in names})
    if seeds[-1] - seeds[0] + 1 != len(seeds):
        shown = ", ".join(map(str, seeds[:8])) + (" ..." if len(seeds) > 8 else "")
        raise ValueError(
            f"the recordings' seeds are not one range ({shown}): replay each run of "
            "consecutive seeds on its own, and merge the results with tacgraph report"
        )

    def unique(key: str) -> tuple:
        return tuple(dict.fromkeys(n[key] for n in names))

    noise = (recordings[0].config or {}).get("oracle_noise")
    oracle_noise = OracleNoiseConfig(**noise) if isinstance(noise, dict) else OracleNoiseConfig()
    source_name = names[0]["tactile"] if tactile == "recorded" else tactile
    try:
        return EvaluationConfig(
            objects=unique("object"),
            estimators=tuple(estimators),
            regimes=unique("regime"),
            tactile=source_name,
            policies=unique("policy"),
            budgets=tuple(int(b) for b in unique("budget")),
            clearances_mm=tuple(float(c) for c in unique("clearance_mm")),
            episodes=len(seeds),
            seed=seeds[0],
            workers=1,
            oracle_noise=oracle_noise,
            **(_sensor_fields(recordings[0], marker_field) if source_name == "learned" else {}),
            check_files=False,
        )
    except (TypeError, ValueError) as error:
        raise ValueError(f"the recordings do not describe one run: {error}") from error
