"""``tacgraph evaluate``: the paper's estimation and insertion protocol, repeatable by seed.

One episode (paper, section VI, "Pose and Contact Estimation" and "Peg Insertion"): a random
grasp; the estimator reset with the t = 0 observation (before poking); the policy's pokes (the
paper's three fixed angled pokes for ``scripted``, three uniformly random ones for ``random``,
the most disputed candidates until the particles agree for ``info-gain``, see
``policies/info_gain.py``), the estimator updated once during each; then the open-loop
insertion ``world.insert(estimate.gripper_T_object_rest)`` from the final rest-pose estimate.
Each step is scored against the simulator's ground truth: ADD over 1000 object surface points,
the contact point's and the contact force's euclidean errors.

Runs cover objects × regimes × estimators × policies × episodes, for one tactile source::

    result = run_evaluation(EvaluationConfig(objects=("wrench",), episodes=2))
    print(result.markdown())
    json.dump(result.to_json(), open("eval.json", "w"))

Repeatability: episode i of every (object, regime) grasps with seed ``seed + i``, so every
estimator and policy sees the same grasps. The tactile source's noise comes from its own
generator keyed by (episode seed, object, regime, tactile source, policy), not by the estimator:
the paper ran every method on the same logged data, and so does this. The estimator's
generator is keyed by (episode seed, object, estimator, regime, tactile source, policy), the
policy's by (episode seed, object, regime, tactile source, policy). None depends on the order
of the runs or on the worker, so ``workers=W`` gives what ``workers=1`` gives, bit for bit (the
timing fields aside); each episode also runs in a world of its own, so none depends on the one
run before it.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import multiprocessing
import time
import zlib
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Protocol

import numpy as np
from tqdm import tqdm

from estimation.geometry.metrics import (
    add_m,
    contact_error_m,
    force_error_n,
    surface_points,
    symmetry_group,
)
from estimation.interface import Estimate, Estimator, Observation, Scene
from estimation.lazy import import_object
from estimation.registry import ESTIMATORS
from policies.info_gain import InfoGainPolicy
from tacgraph_gym.sim.objects import INSERTION_OBJECTS, OBJECT_NAMES
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.sim.pokes import POKE_ACTION_DIM
from tacgraph_gym.sim.world import Frame, Poke, TactileWorld, WorldConfig
from tacgraph_gym.tactile.source import (
    TACTILE_SOURCES,
    OracleNoiseConfig,
    TactileSource,
    default_tactile_source,
    make_tactile_source,
)

__all__ = [
    "POLICIES",
    "REGIMES",
    "EpisodeResult",
    "EvaluationConfig",
    "EvaluationResult",
    "InfoGainPolicy",
    "Policy",
    "RandomPolicy",
    "ScriptedPolicy",
    "StepResult",
    "episode_rngs",
    "policy_rng",
    "run_evaluation",
]

#: The paper's two sensing regimes; ``vision+tactile`` adds the external camera's cloud at t = 0.
REGIMES = ("tactile", "vision+tactile")
#: How the paper names each estimator (tables and ``paper_results.json``).
PAPER_NAMES = {
    "tacgraph": "TacGraph",
    "tacgraph-gn": "TacGraph (GN only)",
    "tacgraph-ties": "TacGraph (ties kept)",
    "icp": "ICP",
    "chsel": "CHSEL",
    "scope-v1": "SCOPE (v1)",
    "scope-v2": "SCOPE (v2)",
}
#: Object surface points for ADD (the paper uses 1000).
ADD_POINTS = 1000
_OBJECT_GROUPS = {"all": OBJECT_NAMES, "insertion": INSERTION_OBJECTS}
_REGIME_TITLES = {"tactile": "Tactile", "vision+tactile": "Vision + Tactile"}


# ----------------------------------------------------------------------------- policies
class Policy(Protocol):
    """What the evaluation asks of a policy: a fresh one is built per episode, reset with
    the known meshes and a generator of its own, then asked for each poke in turn.
    """

    name: str

    def reset(self, scene: Scene, rng: np.random.Generator) -> None:
        """Starts an episode (the meshes; the only randomness the policy may draw from)."""

    def observe(self, observation: Observation) -> None:
        """The latest tactile observation (only learned policies read it)."""

    def next_poke(self, estimate: Estimate, pokes_done: int) -> Poke | None:
        """The next poke given the latest estimate, or None to insert now."""


class ScriptedPolicy:
    """The paper's protocol: its three fixed angled pokes (``PAPER_POKES``), then insert."""

    name = "scripted"

    def reset(self, scene: Scene, rng: np.random.Generator) -> None:
        """Nothing to prepare: the pokes are fixed."""

    def observe(self, observation: Observation) -> None:
        """Unused: the pokes are fixed."""

    def next_poke(self, estimate: Estimate, pokes_done: int) -> Poke | None:
        """The next poke, or None to insert now.

        Args:
            estimate: The estimator's latest output (unused: the pokes are fixed).
            pokes_done: How many pokes this episode has made so far.
        """
        return PAPER_POKES[pokes_done] if pokes_done < len(PAPER_POKES) else None


class RandomPolicy:
    """A baseline: ``pokes`` uniformly random pokes (``Poke.from_action`` of an action drawn
    uniformly from [-1, 1]^4, over the built-in environment's poke region), then insert.

    Args:
        pokes: Pokes per episode (the paper's three by default).
    """

    name = "random"

    def __init__(self, pokes: int = len(PAPER_POKES)):
        self.pokes = pokes
        self._rng: np.random.Generator | None = None

    def reset(self, scene: Scene, rng: np.random.Generator) -> None:
        """Keeps ``rng``: every poke is drawn from it, so a seeded generator repeats them."""
        self._rng = rng

    def observe(self, observation: Observation) -> None:
        """Unused: the pokes are random."""

    def next_poke(self, estimate: Estimate, pokes_done: int) -> Poke | None:
        """A fresh random poke, or None once ``pokes`` have been made.

        Args:
            estimate: The estimator's latest output (unused).
            pokes_done: How many pokes this episode has made so far.
        """
        if self._rng is None:
            raise RuntimeError("RandomPolicy: next_poke() before reset(); call reset() first")
        if pokes_done >= self.pokes:
            return None
        return Poke.from_action(self._rng.uniform(-1.0, 1.0, POKE_ACTION_DIM))


#: Policies by name; each builds a fresh policy per episode.
POLICIES: dict[str, Callable[[], Policy]] = {
    "scripted": ScriptedPolicy,
    "random": RandomPolicy,
    "info-gain": InfoGainPolicy,
}


def make_policy(name: str) -> Policy:
    """A policy by name: one of :data:`POLICIES`, or ``ALGO:PATH`` for a trained SB3 model
    (e.g. ``ppo:policies/checkpoints/ppo_wrench.zip``, see :mod:`policies.learned`).
    """
    if name in POLICIES:
        return POLICIES[name]()
    if ":" in name:
        from policies.learned import LearnedPolicy

        algo, path = name.split(":", 1)
        return LearnedPolicy(algo, path)
    raise ValueError(
        f"unknown policy {name!r}; choose from {', '.join(POLICIES)}, or ALGO:PATH for a "
        "trained model (e.g. ppo:runs/ppo/model.zip)"
    )


# ----------------------------------------------------------------------------- config
@dataclass(frozen=True)
class EvaluationConfig:
    """What to evaluate. Lists are stored as tuples; object groups are expanded.

    Attributes:
        objects: Built-in names, paths to watertight meshes in metres, ``"all"`` (the six)
            or ``"insertion"`` (the four insertion objects).
        estimators: Names from :data:`estimation.registry.ESTIMATORS`.
        regimes: Any of :data:`REGIMES`.
        tactile: A tactile source from :data:`tacgraph_gym.tactile.source.TACTILE_SOURCES`;
            default ``learned`` where the trained models are present, else ``oracle``.
        policies: Names from :data:`POLICIES`.
        episodes: Episodes (grasps) per object and regime.
        seed: Episode i grasps with seed ``seed + i``; non-negative.
        workers: Processes that run episodes in parallel (1: in this process).
        oracle_noise: The ``oracle`` source's noise (unused by other sources).
        world: The world every run starts from; its ``object`` and ``vision`` are replaced
            per object and regime.

    Raises:
        ValueError: For an unknown name (the message lists the valid ones), an empty or
            repeated list entry, or a count out of range.
    """

    objects: tuple[str, ...] = INSERTION_OBJECTS
    estimators: tuple[str, ...] = ("tacgraph",)
    regimes: tuple[str, ...] = ("tactile",)
    tactile: str = field(default_factory=default_tactile_source)
    policies: tuple[str, ...] = ("scripted",)
    episodes: int = 10
    seed: int = 0
    workers: int = 1
    oracle_noise: OracleNoiseConfig = field(default_factory=OracleNoiseConfig)
    world: WorldConfig = field(default_factory=WorldConfig)

    def __post_init__(self):
        # Normalising in a frozen dataclass: the checked, expanded tuples replace the input.
        objects = []
        for item in _as_tuple("objects", self.objects):
            objects.extend(_OBJECT_GROUPS.get(item, (item,)))
        for item in objects:
            _check_object(item)
        _set(self, "objects", _unique("objects", objects, key=object_label))
        _set(self, "estimators", _choices("estimator", self.estimators, ESTIMATORS))
        _set(self, "regimes", _choices("regime", self.regimes, REGIMES))
        policies = _as_tuple("policy", self.policies)
        for name in policies:
            if name not in POLICIES:
                make_policy(name)  # a trained model: check now that it loads
        _set(self, "policies", _unique("policy", policies))
        if self.tactile not in TACTILE_SOURCES:
            raise ValueError(
                f"unknown tactile source {self.tactile!r}; "
                f"choose one of {', '.join(TACTILE_SOURCES)}"
            )
        _check_count("episodes", self.episodes, 1)
        _check_count("workers", self.workers, 1)
        _check_count("seed", self.seed, 0)
        if not isinstance(self.oracle_noise, OracleNoiseConfig):
            raise ValueError("oracle_noise must be an OracleNoiseConfig")
        if not isinstance(self.world, WorldConfig):
            raise ValueError("world must be a WorldConfig")

    def world_config(self, object_spec: str, regime: str) -> WorldConfig:
        """The world for one object and regime."""
        return dataclasses.replace(
            self.world, object=object_spec, vision=regime == "vision+tactile"
        )


def object_label(spec: str) -> str:
    """How an object is called in results: its name, or its mesh file's stem."""
    return spec if spec in OBJECT_NAMES else Path(spec).stem


def _set(config: EvaluationConfig, name: str, value) -> None:
    object.__setattr__(config, name, value)


def _as_tuple(what: str, items) -> tuple[str, ...]:
    if isinstance(items, str):
        items = (items,)
    items = tuple(str(item) for item in items)
    if not items:
        raise ValueError(f"no {what} given")
    return items


def _unique(what: str, items: Sequence[str], key=lambda item: item) -> tuple[str, ...]:
    seen = {}
    for item in items:
        if key(item) in seen:
            raise ValueError(
                f"{what}: {item!r} is listed twice"
                + (f" (same name as {seen[key(item)]!r})" if seen[key(item)] != item else "")
            )
        seen[key(item)] = item
    return tuple(items)


def _choices(what: str, items, valid) -> tuple[str, ...]:
    items = _as_tuple(what, items)
    for item in items:
        if item not in valid:
            raise ValueError(f"unknown {what} {item!r}; choose from {', '.join(valid)}")
    return _unique(what, items)


def _check_object(spec: str) -> None:
    if spec in OBJECT_NAMES or Path(spec).is_file():
        return
    raise ValueError(
        f"unknown object {spec!r}: not one of {', '.join(OBJECT_NAMES)}, "
        f'"all", "insertion", nor an existing mesh file'
    )


def _check_count(name: str, value, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be at least {minimum}, got {value}")


def episode_rngs(
    episode_seed: int, object_name: str, estimator: str, regime: str, tactile: str, policy: str
) -> tuple[np.random.Generator, np.random.Generator]:
    """The (tactile-source, estimator) generators of one episode (see the module docstring).

    Keys are ``zlib.crc32`` of the "|"-joined names, so they are stable across processes and
    Python versions (``hash()`` of a string is not).
    """
    return _keyed_rng(episode_seed, object_name, regime, tactile, policy), _keyed_rng(
        episode_seed, object_name, estimator, regime, tactile, policy
    )


def policy_rng(
    episode_seed: int, object_name: str, regime: str, tactile: str, policy: str
) -> np.random.Generator:
    """The policy's generator of one episode: keyed like the tactile source's, not by the
    estimator, so a random policy makes the same pokes for every estimator (under a tag of
    its own, so its draws are not the sensor's).
    """
    return _keyed_rng(episode_seed, "policy", object_name, regime, tactile, policy)


def _keyed_rng(episode_seed: int, *names: str) -> np.random.Generator:
    key = zlib.crc32("|".join(names).encode("utf-8"))
    return np.random.default_rng([episode_seed, key])


# ----------------------------------------------------------------------------- results
@dataclass(frozen=True)
class StepResult:
    """One estimator update, scored against the truth.

    Attributes:
        t: Step: 0 at the rest grasp, then one per poke.
        add_mm: ADD of the estimated object pose o_t, mm, over 1000 surface points.
        contact_err_mm: Contact point error, mm; None where the truth or the estimate has
            no contact.
        force_err_n: Contact force error, N; None likewise.
        update_ms: Wall time of the estimator's reset (t = 0) or update, ms.
        trusted: The estimator's own ``Estimate.trusted``.
        in_contact: The simulator had a contact at this step.
        detected_contact: The tactile source reported contact (b_t).
    """

    t: int
    add_mm: float
    contact_err_mm: float | None
    force_err_n: float | None
    update_ms: float
    trusted: bool
    in_contact: bool
    detected_contact: bool


@dataclass(frozen=True)
class EpisodeResult:
    """One episode.

    Attributes:
        object: The object's name (a mesh file's stem).
        estimator, regime, tactile, policy: What ran.
        seed: The grasp seed.
        steps: One per estimator update (reset, then each poke).
        final_add_mm: ADD at the last step, mm.
        inserted: The open-loop insertion from the final rest-pose estimate succeeded.
        pokes: The pokes made, in order (angles rad, lengths m, world frame).
        insertion_max_force_n: Largest force the fixture felt, N.
        insertion_depth_m: How deep the true tip went below the fixture's top, m.
        wall_s: Wall time of the whole episode, s.
    """

    object: str
    estimator: str
    regime: str
    tactile: str
    policy: str
    seed: int
    steps: tuple[StepResult, ...]
    final_add_mm: float
    inserted: bool
    pokes: tuple[Poke, ...]
    insertion_max_force_n: float
    insertion_depth_m: float
    wall_s: float

    def to_json(self) -> dict:
        """A JSON-ready dict (pokes as dicts, tuples as lists)."""
        return _jsonable(dataclasses.asdict(self))


@dataclass(frozen=True)
class EvaluationResult:
    """Every episode of a run, in a fixed order: objects, regimes, estimators, policies,
    episodes (each in the config's order).

    Attributes:
        config: What was run.
        episodes: The episodes.
        wall_s: Wall time of the whole run, s.
    """

    config: EvaluationConfig
    episodes: tuple[EpisodeResult, ...]
    wall_s: float

    def to_json(self) -> dict:
        """``{"config": ..., "summary": [...], "episodes": [...]}``, ready for ``json.dump``."""
        config = _jsonable(dataclasses.asdict(self.config))
        for replaced in ("object", "vision"):  # set per object and regime, not by the template
            del config["world"][replaced]
        return {
            "config": config,
            "summary": self.summary(),
            "episodes": [episode.to_json() for episode in self.episodes],
        }

    def summary(self) -> list[dict]:
        """Per object, regime, estimator and policy (the episodes' order): the episode count,
        the mean final ADD (mm), the insertions that succeeded and the mean number of pokes.
        """
        groups: dict[tuple[str, str, str, str], list[EpisodeResult]] = {}
        for episode in self.episodes:
            key = (episode.object, episode.regime, episode.estimator, episode.policy)
            groups.setdefault(key, []).append(episode)
        return [
            {
                "object": key[0],
                "regime": key[1],
                "estimator": key[2],
                "policy": key[3],
                "episodes": len(episodes),
                "final_add_mm_mean": float(np.mean([e.final_add_mm for e in episodes])),
                "inserted": sum(e.inserted for e in episodes),
                "pokes_mean": float(np.mean([len(e.pokes) for e in episodes])),
            }
            for key, episodes in groups.items()
        ]

    def markdown(self) -> str:
        """The paper's Tables I–IV, the t = 0 vs final ADD table and the estimators' update
        times, as Markdown.
        """
        return _report(self)


def _jsonable(value):
    if isinstance(value, dict):
        return {str(key): _jsonable(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(item) for item in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return value


# ----------------------------------------------------------------------------- running
@dataclass(frozen=True)
class _Task:
    """One episode to run; ``index`` is its place in the result."""

    index: int
    object_spec: str
    regime: str
    estimator: str
    policy: str
    seed: int


def _run_episode(
    config: EvaluationConfig, estimator_specs: dict[str, str], task: _Task
) -> EpisodeResult:
    """Runs one episode: grasp, reset, the policy's pokes with updates, insertion.

    Every episode gets a world of its own (about 25 ms more than reusing one): a reused
    world's t = 0 truth still reports the previous episode's last contact (PyBullet's contact
    points are only refreshed by a simulation step, and a reset does not step), which would
    make an episode's result depend on which episode its worker ran before.

    Args:
        config: The run's config.
        estimator_specs: name -> ``"module:Class"``, resolved in the parent process so that
            estimators registered at run time reach the workers too.
        task: Which episode.
    """
    start = time.perf_counter()
    label = object_label(task.object_spec)
    sensor_rng, estimator_rng = episode_rngs(
        task.seed, label, task.estimator, task.regime, config.tactile, task.policy
    )
    kwargs = {"config": config.oracle_noise} if config.tactile == "oracle" else {}
    source: TactileSource = make_tactile_source(config.tactile, **kwargs)
    estimator: Estimator = import_object(estimator_specs[task.estimator])()
    policy = make_policy(task.policy)
    with TactileWorld(config.world_config(task.object_spec, task.regime)) as world:
        mesh = world.object.mesh
        scene = Scene(object_mesh=mesh, environment_mesh=world.environment.mesh)
        policy.reset(scene, policy_rng(task.seed, label, task.regime, config.tactile, task.policy))
        object_points = surface_points(mesh, ADD_POINTS)
        symmetries = symmetry_group(mesh)

        frame = world.reset(seed=task.seed)
        observation = source.observe(frame, sensor_rng)
        policy.observe(observation)
        estimate, update_ms = _timed(estimator.reset, scene, observation, estimator_rng)
        steps = [
            _score(object_points, symmetries, frame, observation.in_contact, estimate, update_ms)
        ]
        pokes: list[Poke] = []
        while (poke := policy.next_poke(estimate, len(pokes))) is not None:
            frame = world.poke(poke)
            pokes.append(poke)
            observation = source.observe(frame, sensor_rng)
            policy.observe(observation)
            estimate, update_ms = _timed(estimator.update, observation)
            steps.append(
                _score(
                    object_points, symmetries, frame, observation.in_contact, estimate, update_ms
                )
            )
        insertion = world.insert(estimate.gripper_T_object_rest)
    return EpisodeResult(
        object=label,
        estimator=task.estimator,
        regime=task.regime,
        tactile=config.tactile,
        policy=task.policy,
        seed=task.seed,
        steps=tuple(steps),
        final_add_mm=steps[-1].add_mm,
        inserted=insertion.success,
        pokes=tuple(pokes),
        insertion_max_force_n=insertion.max_force_n,
        insertion_depth_m=insertion.depth_m,
        wall_s=time.perf_counter() - start,
    )


def _timed(function, *args):
    """``(function(*args), wall time in ms)``."""
    start = time.perf_counter()
    value = function(*args)
    return value, 1e3 * (time.perf_counter() - start)


def _score(
    object_points: np.ndarray,
    symmetries: tuple[np.ndarray, ...],
    frame: Frame,
    detected: bool,
    estimate: Estimate,
    update_ms: float,
) -> StepResult:
    """Scores one estimate against the frame's truth (the paper's metrics).

    Args:
        object_points: (N, 3) m, object frame, the ADD points.
        symmetries: The object's rotational symmetries: ADD is taken over the closest
            equivalent pose (a symmetric object's pose is only defined up to them).
        frame: The frame the estimate is for.
        detected: The tactile source's contact flag b_t.
        estimate: The estimator's output.
        update_ms: How long the estimator took.
    """
    truth = frame.truth
    add = add_m(object_points, estimate.world_T_object, truth.world_T_object, symmetries)
    contact_m = contact_error_m(estimate.contact_point_world, truth.contact_point_world)
    force_n = force_error_n(estimate.contact_force_world, truth.contact_force_world)
    return StepResult(
        t=frame.t,
        add_mm=1e3 * float(add),
        contact_err_mm=None if contact_m is None else 1e3 * float(contact_m),
        force_err_n=None if force_n is None else float(force_n),
        update_ms=update_ms,
        trusted=bool(estimate.trusted),
        in_contact=frame.in_contact,
        detected_contact=bool(detected),
    )


def _tasks(config: EvaluationConfig) -> list[_Task]:
    """Every episode, in the result's order (which keeps each (object, regime) together)."""
    combinations = itertools.product(
        config.objects, config.regimes, config.estimators, config.policies, range(config.episodes)
    )
    return [
        _Task(index, object_spec, regime, estimator, policy, config.seed + episode)
        for index, (object_spec, regime, estimator, policy, episode) in enumerate(combinations)
    ]


def _preflight(config: EvaluationConfig) -> dict[str, str]:
    """Fails fast, before any episode: every estimator imports, every object builds a world.

    Returns:
        The estimators' ``"module:Class"`` specs.
    """
    specs = {name: ESTIMATORS[name] for name in config.estimators}
    for name, spec in specs.items():
        try:
            import_object(spec)()  # building one imports an optional baseline's own dependencies
        except (ImportError, AttributeError) as error:
            raise RuntimeError(f"estimator {name!r} ({spec}) cannot be loaded: {error}") from error
    for object_spec in config.objects:
        TactileWorld(config.world_config(object_spec, "tactile")).close()
    return specs


def run_evaluation(config: EvaluationConfig, progress: bool = True) -> EvaluationResult:
    """Runs every episode of ``config`` and returns the results (see the module docstring).

    With ``config.workers > 1`` the episodes run in spawned processes, which import the
    estimators by their ``"module:Class"`` spec; a script that calls this must do so under
    ``if __name__ == "__main__":`` (spawn re-imports the main module).

    Args:
        config: What to run.
        progress: Show a tqdm progress bar (on stderr).

    Raises:
        ValueError, FileNotFoundError: For an object that does not load.
        RuntimeError: For an estimator that cannot be imported.
    """
    start = time.perf_counter()
    specs = _preflight(config)
    tasks = _tasks(config)
    results: list[EpisodeResult | None] = [None] * len(tasks)
    with tqdm(total=len(tasks), desc="evaluate", unit="episode", disable=not progress) as bar:
        if config.workers == 1:
            for task in tasks:
                results[task.index] = _run_episode(config, specs, task)
                bar.update()
        else:
            _run_parallel(config, specs, tasks, results, bar)
    return EvaluationResult(config, tuple(results), time.perf_counter() - start)


def _run_parallel(config, specs, tasks, results, bar) -> None:
    """Runs the tasks in ``config.workers`` spawned processes."""
    pool = ProcessPoolExecutor(
        max_workers=min(config.workers, len(tasks)),
        mp_context=multiprocessing.get_context("spawn"),
    )
    try:
        futures: dict[Future, int] = {
            pool.submit(_run_episode, config, specs, task): task.index for task in tasks
        }
        for future in as_completed(futures):
            results[futures[future]] = future.result()
            bar.update()
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()


# ----------------------------------------------------------------------------- tables
@cache
def paper_results() -> dict:
    """The paper's real-robot figures (``policies/data/paper_results.json``)."""
    text = resources.files("policies").joinpath("data/paper_results.json").read_text("utf-8")
    return json.loads(text)


def _report(result: EvaluationResult) -> str:
    config = result.config
    labels = [object_label(spec) for spec in config.objects]
    noise = ""
    if config.tactile == "oracle":
        noise = (
            " ("
            + ", ".join(
                f"{item.name} {getattr(config.oracle_noise, item.name)}"
                for item in dataclasses.fields(config.oracle_noise)
            )
            + ")"
        )
    parts = [
        "## TacGraph-Gym evaluation",
        "",
        f"{config.episodes} episode(s) per object and regime, grasp seeds {config.seed}–"
        f"{config.seed + config.episodes - 1}; tactile source `{config.tactile}`{noise}; "
        f"policies {', '.join(config.policies)}; {len(result.episodes)} episodes in "
        f"{result.wall_s:.1f} s.",
        "",
        "Each cell: ours, mean (std) over episodes, then [the paper's real-robot figure] for "
        "reference (— where the paper has none). The paper used learned tactile models on a "
        "real robot; these runs are simulated.",
    ]
    tables = _Tables(result, labels)
    parts += tables.pose()
    parts += tables.contact()
    parts += tables.force()
    parts += tables.insertion()
    parts += tables.add_t0_vs_final()
    parts += tables.update_time()
    return "\n".join(parts) + "\n"


@dataclass(frozen=True)
class _Row:
    """One row of a table: what ran."""

    regime: str
    estimator: str
    policy: str

    @property
    def paper_name(self) -> str:
        """The estimator as the paper calls it (its name where the paper has none)."""
        return PAPER_NAMES.get(self.estimator, self.estimator)


class _Tables:
    """Builds each table from the episodes; rows = regime × estimator (× policy)."""

    def __init__(self, result: EvaluationResult, labels: list[str]):
        self.config = result.config
        self.episodes = result.episodes
        self.labels = labels
        self.paper = paper_results()
        combinations = itertools.product(
            self.config.regimes, self.config.estimators, self.config.policies
        )
        self.rows = [_Row(*combination) for combination in combinations]

    # --- helpers
    def _select(self, row: _Row, label: str | None = None) -> list[EpisodeResult]:
        return [
            episode
            for episode in self.episodes
            if (episode.regime, episode.estimator, episode.policy)
            == (row.regime, row.estimator, row.policy)
            and (label is None or episode.object == label)
        ]

    def _method(self, row: _Row) -> str:
        several = len(self.config.policies) > 1
        return f"{row.paper_name} · {row.policy}" if several else row.paper_name

    def _lead(self, row: _Row) -> list[str]:
        """The first two cells of a row: regime and method."""
        return [_REGIME_TITLES[row.regime], self._method(row)]

    def _paper(self, row: _Row, *keys: str):
        """The paper's figure for this row, or None (non-paper policies, objects, methods)."""
        if row.policy != "scripted":
            return None
        node = self.paper
        for key in keys:
            if not isinstance(node, dict) or key not in node:
                return None
            node = node[key]
        return node

    def _cell(self, values: list[float], paper: list[float] | None) -> str:
        reference = f"{paper[0]:.2f} ({paper[1]:.2f})" if paper else "—"
        return f"{_mean_std(values)} [{reference}]"

    # --- the tables
    def pose(self) -> list[str]:
        header = ["Regime", "Method", *self.labels]
        lines = []
        for row in self.rows:
            cells = []
            for label in self.labels:
                values = [episode.final_add_mm for episode in self._select(row, label)]
                paper = self._paper(row, "pose_add_mm", row.regime, row.paper_name, label)
                cells.append(self._cell(values, paper))
            lines.append([*self._lead(row), *cells])
        return _section("Table I — Pose estimation: ADD of the final estimate (mm)", header, lines)

    def contact(self) -> list[str]:
        header = ["Regime", "Method", *self.labels, "Overall"]
        lines = []
        for row in self.rows:
            cells = []
            for label in [*self.labels, None]:
                values = _step_values(self._select(row, label), "contact_err_mm")
                key = "overall" if label is None else label
                paper = self._paper(row, "contact_error_mm", row.regime, row.paper_name, key)
                cells.append(self._cell(values, paper))
            lines.append([*self._lead(row), *cells])
        note = (
            "Over every step where both the truth and the estimate have a contact; the "
            "paper's Overall is over its six objects."
        )
        return _section("Table II — Contact point estimation: error (mm)", header, lines, note=note)

    def force(self) -> list[str]:
        header = ["Method", *[_REGIME_TITLES[regime] for regime in self.config.regimes]]
        lines = []
        for estimator, policy in itertools.product(self.config.estimators, self.config.policies):
            cells = []
            for regime in self.config.regimes:
                row = _Row(regime, estimator, policy)
                values = _step_values(self._select(row), "force_err_n")
                paper = self._paper(row, "force_error_n", regime, row.paper_name)
                cells.append(self._cell(values, paper))
            lines.append([self._method(row), *cells])
        note = (
            "Over every step where both the truth and the estimate have a contact, every "
            "object (the paper: its six)."
        )
        return _section("Table III — Contact force estimation: error (N)", header, lines, note=note)

    def insertion(self) -> list[str]:
        title = "Table IV — Peg insertion: success / attempts"
        labels = [
            object_label(spec)
            for spec in self.config.objects
            if spec in INSERTION_OBJECTS or spec not in OBJECT_NAMES
        ]
        if not labels:
            return ["", f"### {title}", "", "(no insertion object evaluated)"]
        header = ["Object"] + [
            f"{self._method(row)} ({_REGIME_TITLES[row.regime]})" for row in self.rows
        ]
        lines = []
        for label in [*labels, None]:
            cells = []
            for row in self.rows:
                episodes = [
                    episode
                    for episode in self._select(row)
                    if (episode.object in labels if label is None else episode.object == label)
                ]
                k = sum(episode.inserted for episode in episodes)
                paper = None
                if row.regime == "tactile":  # the paper inserted in the tactile regime only
                    key = "overall" if label is None else label
                    paper = self._paper(row, "insertion_success_tactile", row.paper_name, key)
                reference = f"{paper[0]} / {paper[1]}" if paper else "—"
                cells.append(f"{k} / {len(episodes)} [{reference}]")
            lines.append(["Overall" if label is None else label, *cells])
        pokes = []
        for row in self.rows:
            episodes = [episode for episode in self._select(row) if episode.object in labels]
            counts = [len(episode.pokes) for episode in episodes]
            reference = len(PAPER_POKES) if row.policy == "scripted" else "—"
            pokes.append(f"{_mean_std(counts)} [{reference}]")
        lines.append(["Pokes per episode", *pokes])
        note = (
            "Open loop from the final rest-pose estimate. The paper inserted in the tactile "
            "regime only; its Overall is over its four objects. Pokes per episode: mean (std) "
            "over the same episodes (the paper made three)."
        )
        return _section(title, header, lines, note=note)

    def add_t0_vs_final(self) -> list[str]:
        header = ["Regime", "Method", *self.labels]
        lines = []
        for row in self.rows:
            cells = []
            for label in self.labels:
                episodes = self._select(row, label)
                first = [episode.steps[0].add_mm for episode in episodes]
                final = [episode.final_add_mm for episode in episodes]
                cells.append(f"{_mean_std(first)} → {_mean_std(final)}")
            lines.append([*self._lead(row), *cells])
        note = (
            "Local geometry alone (t = 0, before any poke) against the estimate after the "
            "pokes: what contact resolves that the tactile point cloud cannot."
        )
        return _section("ADD at t = 0 vs final (mm)", header, lines, note=note)

    def update_time(self) -> list[str]:
        header = ["Regime", "Method", "Reset (ms)", "Update (ms)", "Episodes"]
        lines = []
        for row in self.rows:
            episodes = self._select(row)
            reset = [step.update_ms for episode in episodes for step in episode.steps[:1]]
            update = [step.update_ms for episode in episodes for step in episode.steps[1:]]
            times = [_mean_std(reset), _mean_std(update), str(len(episodes))]
            lines.append([*self._lead(row), *times])
        note = (
            "Wall time of the estimator's reset (t = 0: initial particles, ICP, set-up) and of "
            "each later update, mean (std) over every step of every object (the paper reports "
            "no timings). Each estimator runs with its own particle settings."
        )
        return _section("Update time per estimator (ms)", header, lines, note=note)


def _step_values(episodes: list[EpisodeResult], name: str) -> list[float]:
    return [
        getattr(step, name)
        for episode in episodes
        for step in episode.steps
        if getattr(step, name) is not None
    ]


def _mean_std(values) -> str:
    """``"mean (std)"`` with two decimals (population std, ddof 0), or — for no values."""
    if len(values) == 0:
        return "—"
    array = np.asarray(values, dtype=float)
    return f"{array.mean():.2f} ({array.std():.2f})"


def _section(title: str, header: list[str], rows: list[list[str]], note: str = "") -> list[str]:
    lines = ["", f"### {title}", ""]
    if note:
        lines += [note, ""]
    return lines + _markdown_table(header, rows)


def _markdown_table(header: list[str], rows: list[list[str]]) -> list[str]:
    """A Markdown table with padded columns, so it also reads in a terminal."""
    widths = [max(len(line[i]) for line in [header, *rows]) for i in range(len(header))]

    def render(cells):
        return (
            "| "
            + " | ".join(cell.ljust(width) for cell, width in zip(cells, widths, strict=True))
            + " |"
        )

    rule = "|" + "|".join("-" * (width + 2) for width in widths) + "|"
    return [render(header), rule, *[render(row) for row in rows]]
