"""``tacgraph evaluate``: the paper's estimation and insertion protocol, repeatable by seed.

One episode (paper, section VI, "Pose and Contact Estimation" and "Peg Insertion") is a
random grasp, the estimator reset with the t = 0 observation (before poking), the policy's
pokes (:mod:`policies.scripted`, :mod:`policies.info_gain`), the estimator updated once
during each, then the open-loop insertion from the final rest-pose estimate; the steps are
:class:`tacgraph_gym.envs.episode.EpisodeRunner`'s, as in the env, and each is scored
against the simulator's ground truth.

Runs cover objects × regimes × clearances × budgets × estimators × policies × episodes, for
one tactile source. A budget caps the policy's pokes; the ``hindsight`` reference
(:mod:`policies.evaluation.hindsight`) replays each grasp with every candidate poke, and
``best-fixed`` (:mod:`policies.evaluation.best_fixed`) with every order of the paper's pokes;
each runs once per grasp for all budgets together::

    if __name__ == "__main__":  # the default two workers are processes of their own
        result = run_evaluation(EvaluationConfig(objects=("wrench",), episodes=2))
        print(evaluation_markdown(result))  # policies.evaluation.report
        json.dump(result.to_json(), open("eval.json", "w"))

Repeatability: episode i of every (object, regime) grasps with seed ``seed + i``, so every
estimator and policy sees the same grasps. The tactile source's noise comes from its own
generator keyed by (episode seed, object, regime, tactile source), neither by the estimator
nor by the policy: the paper ran every method on the same logged data, and so does this. The
estimator's generator is keyed by (episode seed, object, estimator, regime, tactile source),
not by the policy, so policies that make the same pokes get the same episode and differ by
their choices alone (:func:`~policies.evaluation.rngs.episode_rngs`); the policy's own
generator is keyed by (episode seed, object, regime, tactile source, policy). None depends on
the order of the runs or on the worker, so ``workers=W`` gives what ``workers=1`` gives, bit for
bit (the timing fields aside); each episode also runs in a world of its own, so none depends on
the one run before it.
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import functools
import io
import itertools
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from PIL import Image
from tqdm import tqdm

from estimation.geometry.se3 import transform_points
from estimation.interface import Estimator
from estimation.registry import ESTIMATORS, EstimatorSpec
from policies.distributed.tasks import Backend
from policies.evaluation.best_fixed import play_fixed_sequences, select_best_fixed
from policies.evaluation.config import BEST_FIXED, HINDSIGHT, EvaluationConfig, object_label
from policies.evaluation.hindsight import hindsight_best
from policies.evaluation.journal import Journal
from policies.evaluation.results import EpisodeResult, EvaluationResult, StepResult, _jsonable
from policies.evaluation.rngs import SHARED_KEYS, episode_rngs, policy_rng
from policies.scripted import make_policy
from policies.stamp import Stamp
from tacgraph_gym.envs.episode import EpisodeRunner, EpisodeStep
from tacgraph_gym.envs.recording import RecordedStep, Recording, write_recording
from tacgraph_gym.sim.insertion import InsertionResult
from tacgraph_gym.sim.pokes import Poke
from tacgraph_gym.sim.scene_figure import annotate_scene
from tacgraph_gym.sim.world import TactileWorld

__all__ = ["EvaluationConfig", "episode_rngs", "policy_rng", "run_evaluation"]


@dataclass(frozen=True)
class _Task:
    """One grasp to run for one policy: at one budget, or at every budget for a reference."""

    object_spec: str
    regime: str
    clearance_mm: float
    budgets: tuple[int, ...]
    estimator: str
    policy: str
    seed: int


#: Which episodes ``run_evaluation`` pictures.
THUMBNAILS = ("none", "first", "all")


@dataclass(frozen=True)
class _Extras:
    """What a run keeps besides the results: pictures and recordings.

    Attributes:
        thumbnails: Which of the policies' episodes to picture: ``"none"``, ``"first"`` (the
            first grasp of every cell) or ``"all"``.
        record_dir: Write each policy's episodes there as recordings (None: none).
        provenance: The run's stamp, for the recordings.
    """

    thumbnails: str = "none"
    record_dir: str | None = None
    provenance: tuple[tuple[str, str], ...] = ()


def _run_task(
    config: EvaluationConfig,
    estimator_specs: dict[str, EstimatorSpec],
    extras: _Extras,
    task: _Task,
) -> list[EpisodeResult]:
    """The task's episodes: the policy's at its budget, or a reference's at each.

    ``best-fixed`` returns every sequence's episodes; :func:`run_evaluation` keeps the best.

    Args:
        config: The run's config.
        estimator_specs: name -> its :class:`~estimation.registry.EstimatorSpec`, resolved in
            the parent process so that estimators registered at run time reach the workers
            too.
        extras: Pictures (:attr:`EpisodeResult.thumbnail_png`, as ``extras.thumbnails`` asks)
            and recordings of the policy's episodes; the references' episodes are neither
            pictured nor recorded.
        task: Which grasp, policy and budget(s).
    """
    if task.policy == HINDSIGHT:
        best = hindsight_best(
            lambda pokes: _play(config, estimator_specs, task, len(pokes), pokes),
            task.budgets,
        )
        return [replace(best[budget], budget=budget) for budget in task.budgets]
    if task.policy == BEST_FIXED:
        return play_fixed_sequences(
            lambda pokes, budget: _play(config, estimator_specs, task, budget, pokes),
            task.budgets,
        )
    return [_play(config, estimator_specs, task, task.budgets[0], None, extras)]


def _play(
    config: EvaluationConfig,
    estimator_specs: dict[str, EstimatorSpec],
    task: _Task,
    budget: int,
    pokes_given: Sequence[Poke] | None,
    extras: _Extras | None = None,
) -> EpisodeResult:
    """Runs one episode: grasp, reset, pokes with updates, insertion.

    Every episode gets a world of its own: a reused world's t = 0 truth still reports the
    previous episode's last contact (PyBullet's contact points are only refreshed by a
    simulation step, and a reset does not step), which would make an episode's result
    depend on which episode its worker ran before.

    Args:
        config: The run's config.
        estimator_specs: The estimators' specs, by name.
        task: Which episode.
        budget: The most pokes the policy may make.
        pokes_given: Make exactly these pokes instead of asking the task's policy (the
            hindsight search's replays).
        extras: Whether to picture the last step before the insertion
            (:func:`episode_thumbnail`) and where to record the episode
            (:mod:`tacgraph_gym.envs.recording`); None: neither (the references' replays).
    """
    start = time.perf_counter()
    label = object_label(task.object_spec)
    sensor_rng, estimator_rng = episode_rngs(
        task.seed, label, task.estimator, task.regime, config.tactile,
        task.policy if config.rngs_by_policy else None,
    )  # fmt: skip
    sensors = config.sensors(task.seed)
    source = config.tactile_source(sensors)
    estimator: Estimator = estimator_specs[task.estimator].build(task.estimator)
    world_config = config.world_config(task.object_spec, task.regime, task.clearance_mm, sensors)
    with TactileWorld(world_config) as world:
        episode = EpisodeRunner(world, source, estimator)
        policy = None
        if pokes_given is None:
            policy = make_policy(task.policy)
            rng = policy_rng(task.seed, label, task.regime, config.tactile, task.policy)
            policy.reset(episode.scene, rng, budget)
        step = episode.reset(task.seed, sensor_rng, estimator_rng)
        steps = [StepResult.of(step)]
        played = [step]
        pokes: list[Poke] = []
        while len(pokes) < budget:
            if policy is None:
                assert pokes_given is not None
                given = len(pokes) < len(pokes_given)
                poke: Poke | None = pokes_given[len(pokes)] if given else None
            else:
                policy.observe(step.observation)
                poke = policy.next_poke(step.estimate, len(pokes))
            if poke is None:
                break
            step = episode.poke(poke)
            pokes.append(poke)
            steps.append(StepResult.of(step))
            played.append(step)
        pictured = extras is not None and (
            extras.thumbnails == "all"
            or (extras.thumbnails == "first" and task.seed == config.seed)
        )
        picture = episode_thumbnail(world, step) if pictured else None
        insertion = episode.insert()
        if extras is not None and extras.record_dir is not None:
            _record(config, task, budget, label, world, played, insertion, extras)
    return EpisodeResult(
        object=label,
        estimator=task.estimator,
        regime=task.regime,
        tactile=config.tactile,
        policy=task.policy,
        seed=task.seed,
        budget=budget,
        clearance_mm=task.clearance_mm,
        steps=tuple(steps),
        final_add_mm=steps[-1].add_mm,
        inserted=insertion.success,
        pokes=tuple(pokes),
        insertion_max_force_n=insertion.max_force_n,
        insertion_depth_m=insertion.depth_m,
        wall_s=time.perf_counter() - start,
        thumbnail_png=picture,
    )


def episode_thumbnail(world: TactileWorld, step: EpisodeStep) -> str:
    """The scene with the estimate over the truth, beside both pads, as base64 PNG.

    The scene (320 × 240 px) in the paper's colours (:meth:`TactileWorld.render_scene`) with a
    legend, a scale bar, the ADD and the last poke's direction
    (:func:`~tacgraph_gym.sim.scene_figure.annotate_scene`), the left pad's RGB image above the
    right's, at the step given.
    """
    frame, estimate = step.frame, step.estimate
    center = transform_points(frame.truth.world_T_object, world.object.mesh.centroid)
    target = (float(center[0]), float(center[1]), float(center[2]))
    scene = world.render_scene(
        frame,
        width_px=320,
        height_px=240,
        target_world_m=target,
        estimate_world_T_object=estimate.world_T_object,
        estimate_contact_world=estimate.contact_point_world,
    )
    poke = frame.poke
    scene = annotate_scene(
        scene,
        world.scene_camera(320, 240, target_world_m=target),
        f"t = {frame.t}",
        [f"ADD {step.errors.add_mm:.2f} mm"],
        scale_at_world_m=center,
        poke_direction_world=None if poke is None else poke.direction_world,
        poke_end_world_m=None if poke is None else frame.world_T_gripper[:3, 3],
    )
    pads = [Image.fromarray(getattr(frame, side).rgb) for side in ("left", "right")]
    pad_h = 240 // 2
    pads = [pad.resize((round(pad.width * pad_h / pad.height), pad_h)) for pad in pads]
    sheet = Image.new("RGB", (320 + 4 + pads[0].width, 240), "white")
    sheet.paste(Image.fromarray(scene), (0, 0))
    sheet.paste(pads[0], (324, 0))
    sheet.paste(pads[1], (324, pad_h))
    buffer = io.BytesIO()
    sheet.save(buffer, format="PNG", optimize=True)
    return base64.b64encode(buffer.getvalue()).decode("ascii")


def recording_name(task: _Task, label: str, budget: int) -> str:
    """The file name of a task's recording: its names, budget, clearance and seed."""
    parts = [label, task.estimator, task.regime, task.policy, f"b{budget}",
             f"c{task.clearance_mm:g}", f"s{task.seed}"]  # fmt: skip
    return (
        "_".join("".join(c if c.isalnum() or c in "-." else "-" for c in p) for p in parts) + ".h5"
    )


def _record(
    config: EvaluationConfig,
    task: _Task,
    budget: int,
    label: str,
    world: TactileWorld,
    played: list[EpisodeStep],
    insertion: InsertionResult,
    extras: _Extras,
) -> None:
    """Writes the episode's recording into ``extras.record_dir``."""
    assert extras.record_dir is not None
    episode = {"object": label, "estimator": task.estimator, "regime": task.regime,
               "tactile": config.tactile, "policy": task.policy, "seed": task.seed,
               "budget": budget, "clearance_mm": task.clearance_mm}  # fmt: skip
    if not config.rngs_by_policy:
        episode["rng_keys"] = SHARED_KEYS
    recording = Recording(
        episode=episode,
        object_mesh=world.object.mesh,
        environment_mesh=world.environment.mesh,
        steps=tuple(RecordedStep(s.frame, s.observation, s.estimate) for s in played),
        insertion=insertion,
        provenance=dict(extras.provenance),
        config=_jsonable(dataclasses.asdict(config)),
        rest_rgb=_rest_images(world),
    )
    write_recording(Path(extras.record_dir) / recording_name(task, label, budget), recording)


def _rest_images(world: TactileWorld) -> tuple[Any, Any]:
    """The world's two pads' rest images (what a robot records of its sensors)."""
    from tacgraph_gym.tactile.learned import no_contact_image

    pad = world.config.pad
    return no_contact_image(pad), no_contact_image(world.config.right_pad or pad)


def task_key(task: _Task) -> str:
    """A task's identity in a journal: its fields as sorted JSON."""
    return json.dumps(dataclasses.asdict(task), sort_keys=True)


def _tasks(config: EvaluationConfig) -> list[_Task]:
    """Every task: per object, regime, clearance, budget (but hindsight's), estimator, policy."""
    tasks = []
    for object_spec, regime, clearance, estimator, policy, episode in itertools.product(
        config.objects,
        config.regimes,
        config.clearances_mm,
        config.estimators,
        config.policies,
        range(config.episodes),
    ):
        seed = config.seed + episode
        references = (HINDSIGHT, BEST_FIXED)
        groups = [config.budgets] if policy in references else [(b,) for b in config.budgets]
        tasks += [
            _Task(object_spec, regime, clearance, budgets, estimator, policy, seed)
            for budgets in groups
        ]
    return tasks


def _order(config: EvaluationConfig) -> Callable[[EpisodeResult], tuple[int, ...]]:
    """The sort key that puts episodes in the result's order (see :class:`EvaluationResult`)."""
    places = [
        {value: index for index, value in enumerate(values)}
        for values in (
            [object_label(spec) for spec in config.objects],
            config.regimes,
            config.clearances_mm,
            config.budgets,
            config.estimators,
            config.policies,
        )
    ]

    def key(episode: EpisodeResult) -> tuple[int, ...]:
        fields = (episode.object, episode.regime, episode.clearance_mm, episode.budget,
                  episode.estimator, episode.policy)  # fmt: skip
        return (*(place[field] for place, field in zip(places, fields, strict=True)), episode.seed)

    return key


def _preflight(config: EvaluationConfig) -> dict[str, EstimatorSpec]:
    """Fails fast, before any episode: every estimator imports, every world builds.

    A world per object and clearance (its fixture must fit).

    Returns:
        The estimators' specs, by name.
    """
    specs = {name: ESTIMATORS[name] for name in config.estimators}
    for name, spec in specs.items():
        try:
            spec.build(name)  # building one imports an optional baseline's own dependencies
        except (ImportError, AttributeError) as error:
            raise RuntimeError(
                f"estimator {name!r} ({spec.target}) cannot be loaded: {error}"
            ) from error
    for object_spec, clearance_mm in itertools.product(config.objects, config.clearances_mm):
        TactileWorld(config.world_config(object_spec, "tactile", clearance_mm)).close()
    return specs


def run_evaluation(
    config: EvaluationConfig,
    progress: bool = True,
    command: str | None = None,
    journal: Journal | None = None,
    backend: Backend | None = None,
    thumbnails: str = "none",
    record_dir: str | os.PathLike | None = None,
) -> EvaluationResult:
    """Runs every episode of ``config`` and returns the results (see the module docstring).

    ``best-fixed`` keeps, of the sequences it played, the best per object, clearance and
    budget (:func:`~policies.evaluation.best_fixed.select_best_fixed`).

    The grasps run on ``backend`` (:class:`~policies.distributed.tasks.Backend`): by default
    ``config.workers`` spawned processes, or this process for one; ``Backend("ray", ...)``
    runs each as a Ray task. Workers import the estimators by their ``"module:Class"`` spec; a
    script that runs this with workers must do so under ``if __name__ == "__main__":`` (spawn
    re-imports the main module). The results do not depend on the backend.

    Args:
        config: What to run.
        progress: Show a tqdm progress bar (on stderr).
        command: The command line to stamp the result with (:meth:`Stamp.collect`).
        journal: Record each finished task there, and skip those it already holds (a
            resumed run, :mod:`policies.evaluation.journal`).
        backend: Where the grasps run; None: ``Backend("process", config.workers)``.
        thumbnails: Picture the policies' episodes for the HTML report: ``"none"``,
            ``"first"`` (the first grasp of every cell: object, regime, clearance, budget,
            estimator, policy) or ``"all"``.
        record_dir: Write every episode of the policies (not the references' replays) there,
            one HDF5 file each (:mod:`tacgraph_gym.envs.recording`); a folder the workers
            can write to.

    Raises:
        ValueError, FileNotFoundError: For an object that does not load.
        RuntimeError: For an estimator that cannot be imported, or a Ray backend without
            Ray.
    """
    if backend is None:
        backend = Backend("process", workers=config.workers)
    stamp = Stamp.collect(command)
    start = time.perf_counter()
    specs = _preflight(config)
    tasks = _tasks(config)
    results: list[EpisodeResult] = []
    done = {} if journal is None else journal.done
    for task in tasks:
        results += done.get(task_key(task), [])
    todo = [task for task in tasks if task_key(task) not in done]

    if thumbnails not in THUMBNAILS:
        raise ValueError(f"thumbnails must be one of {', '.join(THUMBNAILS)}, got {thumbnails!r}")
    extras = _Extras(
        thumbnails=thumbnails,
        record_dir=None if record_dir is None else str(record_dir),
        provenance=tuple((key, str(value)) for key, value in stamp.to_json().items()),
    )
    finished = backend.map(functools.partial(_run_task, config, specs, extras), todo)
    # closing: an error here (the journal's disk full, Ctrl-C) cancels the tasks at once.
    with tqdm(
        total=len(tasks), initial=len(tasks) - len(todo), desc="evaluate", unit="grasp",
        disable=not progress,
    ) as bar, contextlib.closing(finished):  # fmt: skip
        for index, played in finished:
            if journal is not None:
                journal.record(task_key(todo[index]), played)
            results.extend(played)
            bar.update()
    fixed = [episode for episode in results if episode.policy == BEST_FIXED]
    if fixed:
        kept = select_best_fixed(fixed)
        results = [episode for episode in results if episode.policy != BEST_FIXED] + kept
    episodes = tuple(sorted(results, key=_order(config)))
    return EvaluationResult(config, episodes, time.perf_counter() - start, stamp)
