"""``tacgraph bench``: how long the hot paths take, median over repeats, on one core.

The tables: a grasp (``TactileWorld.reset``, which includes rendering the t = 0 pads), a
poke (``TactileWorld.poke``: approach, settle, observe, retract) and rendering both pads
alone, per object; the learned tactile models on both pads; the estimator's update by
particle count K and step T (TacGraph by K, the baselines with their own particle
settings); the time a policy (``info-gain``, or those named) takes to choose a poke
(TacGraph, K = 16); and a
whole episode (grasp, pokes, estimation, insertion: ``scripted``, TacGraph, K = 16). They
are printed as Markdown, stamped (:class:`policies.stamp.Stamp`), beside :data:`TARGETS_MS`.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from estimation.geometry.se3 import invert_pose
from estimation.interface import Observation, Scene
from estimation.validate import check_positive_int
from policies.markdown import section
from policies.stamp import Stamp, machine_description
from tacgraph_gym.sim.objects import OBJECT_NAMES
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES

if TYPE_CHECKING:
    from tacgraph_gym.sim.frame import Frame
    from tacgraph_gym.sim.world import TactileWorld
    from tacgraph_gym.tactile.learned import LearnedTactileSource

__all__ = [
    "TARGETS_MS",
    "BenchConfig",
    "bench_episode",
    "bench_estimator",
    "bench_markdown",
    "bench_object",
    "bench_policy",
    "bench_tactile_models",
    "machine_description",
    "run_benchmark",
]


def _world(name: str, pad_stream_frames: int = 1) -> TactileWorld:
    """A world holding ``name`` (PyBullet loads here, not when the command line is built)."""
    from tacgraph_gym.sim.world import TactileWorld, WorldConfig

    return TactileWorld(WorldConfig(object=name, pad_stream_frames=pad_stream_frames))


#: Target wall times on one core, ms: what each operation may take.
TARGETS_MS = {
    "reset_ms": 200.0,
    "poke_ms": 100.0,
    "pads_ms": 20.0,
    "update_ms_k16": 20.0,
    "choose_ms_k16": 30.0,
    "choose_ms_learned": 1.0,
    "tactile_models_ms": 10.0,
    "episode_ms": 1000.0,
}
#: Particles of the policy and episode rows, and at most this many episodes per object.
POLICY_PARTICLES = 16
POLICY_EPISODES = 3
#: Particle counts and step windows (updates T-2..T+2) of the estimator rows.
ESTIMATOR_PARTICLES = (1, 4, 16, 64)
ESTIMATOR_STEPS = (1, 3, 10, 30)


@dataclass(frozen=True)
class BenchConfig:
    """What ``tacgraph bench`` times.

    Attributes:
        objects: Object names, or ``("all",)`` for every built-in object.
        repeats: Grasps per object (at most :data:`POLICY_EPISODES` of them for the policy
            and episode tables, at most 5 for the learned models').
        one_core: Pin the process to one core (the budget the targets are for).
        estimators: Estimators whose update time to measure (none: no estimator tables;
            the policy and episode tables need ``tacgraph``).
        particles: TacGraph's particle counts K in the estimator table.
        steps: Steps T of the estimator table (each the median over updates T-2..T+2).
        policies: The policies whose choice of a poke to time (names
            :func:`policies.scripted.make_policy` knows, e.g. ``ppo:PATH``).

    Raises:
        ValueError: For no objects, or a count that is not a positive integer.
    """

    objects: tuple[str, ...] = ("all",)
    repeats: int = 10
    one_core: bool = True
    estimators: tuple[str, ...] = ("tacgraph",)
    particles: tuple[int, ...] = ESTIMATOR_PARTICLES
    steps: tuple[int, ...] = ESTIMATOR_STEPS
    policies: tuple[str, ...] = ("info-gain",)

    def __post_init__(self):
        if not self.objects:
            raise ValueError("objects: name at least one object, or all")
        check_positive_int("repeats", self.repeats)
        for name in ("particles", "steps"):
            values = getattr(self, name)
            if not values:
                raise ValueError(f"{name} must list at least one count")
            for value in values:
                check_positive_int(name, value)
        for name in ("objects", "estimators", "particles", "steps", "policies"):
            object.__setattr__(self, name, tuple(getattr(self, name)))

    @property
    def object_names(self) -> tuple[str, ...]:
        """The objects, ``all`` expanded."""
        return OBJECT_NAMES if self.objects == ("all",) else self.objects


def _pin_to_one_core() -> None:
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})


def bench_object(name: str, repeats: int) -> dict[str, Any]:
    """Median timings for one object over ``repeats`` grasps and their paper pokes."""
    reset_s, poke_s, pads_s = [], [], []
    with _world(name) as world:
        world.reset(seed=10_000)  # warm caches (embree BVH, PyBullet shapes)
        for seed in range(repeats):
            start = time.perf_counter()
            frame = world.reset(seed=seed)
            reset_s.append(time.perf_counter() - start)
            for poke in PAPER_POKES:
                start = time.perf_counter()
                frame = world.poke(poke)
                poke_s.append(time.perf_counter() - start)
            gripper_T_object = invert_pose(frame.world_T_gripper) @ frame.truth.world_T_object
            rng = np.random.default_rng(seed)
            for _ in range(5):
                start = time.perf_counter()
                world._pads.render(gripper_T_object, frame.truth.in_hand_T, world.gap_m, rng)
                pads_s.append(time.perf_counter() - start)
    return {
        "object": name,
        "reset_ms": 1e3 * float(np.median(reset_s)),
        "poke_ms": 1e3 * float(np.median(poke_s)),
        "poke_p90_ms": 1e3 * float(np.percentile(poke_s, 90)),
        "pads_ms": 1e3 * float(np.median(pads_s)),
    }


def _observations(name: str, steps: int, seed: int) -> tuple[Scene, list[Observation]]:
    """The scene and ``steps + 1`` oracle observations of one grasp, poked again and again.

    The pokes are the paper's three in turn, so every K sees the same inputs.
    """
    from tacgraph_gym.tactile.oracle import OracleTactileSource

    source = OracleTactileSource()
    rng = np.random.default_rng(seed)
    with _world(name) as world:
        scene = Scene(world.object.mesh, world.environment.mesh)
        observations = [source.observe(world.reset(seed=seed), rng)]
        for step in range(steps):
            observations.append(source.observe(world.poke(PAPER_POKES[step % 3]), rng))
    return scene, observations


def bench_estimator(
    name: str = "tacgraph",
    object_name: str = "rectangle",
    particles: Sequence[int] = ESTIMATOR_PARTICLES,
    steps: Sequence[int] = ESTIMATOR_STEPS,
    episodes: int = 2,
) -> list[dict[str, Any]]:
    """Update time by particle count K and step T, one row per (K, T).

    TacGraph runs once per K in ``particles``; every other estimator runs once, with its own
    particle settings (its defaults), and its rows report the particle count it kept.

    Each row also gives how many particles an update at that step works on (those with a
    finite cost before it: TacGraph retires hopeless and duplicate ones) and the update
    time divided by that count. iSAM2 promises an update whose cost does not grow with T;
    where particles retire, the total falls, and the time per particle shows what iSAM2
    itself costs (plus, with step control, the LM redos, which are per step).
    """
    from estimation.registry import make_estimator
    from estimation.tacgraph.config import TacGraphConfig

    horizon = max(steps) + 2
    inputs = [_observations(object_name, horizon, seed) for seed in range(episodes)]
    # One untimed episode first: the first use in a process loads the compiled SDF kernels
    # (numba's disk cache, ~0.3 s) and builds the SDF grids, once per process, not per reset.
    scene, observations = inputs[0]
    warm_up = make_estimator(name)
    warm_up.reset(scene, observations[0], np.random.default_rng(0))
    warm_up.update(observations[1])
    rows = []
    particle_counts: list[int | None] = list(particles) if name == "tacgraph" else [None]
    for count in particle_counts:
        # Step -> (update ms, particles it worked on) of each episode.
        per_step: dict[int, list[tuple[float, int]]] = {t: [] for t in range(1, horizon + 1)}
        init_ms = []
        for scene, observations in inputs:
            kwargs = {"config": TacGraphConfig(particles=count)} if count is not None else {}
            estimator = make_estimator(name, **kwargs)
            start = time.perf_counter()
            estimate = estimator.reset(scene, observations[0], np.random.default_rng(0))
            init_ms.append(1e3 * (time.perf_counter() - start))
            for t, observation in enumerate(observations[1:], start=1):
                live = max(1, sum(np.isfinite(p.cost) for p in estimate.particles))
                start = time.perf_counter()
                estimate = estimator.update(observation)
                per_step[t].append((1e3 * (time.perf_counter() - start), live))
            # After the updates: TacGraph draws more particles at t = 0 than it keeps.
            kept = count if count is not None else len(estimate.particles)
        for t in steps:
            pairs = [pair for step in range(t - 2, t + 3) for pair in per_step.get(step, [])]
            window, counts = (np.array(column) for column in zip(*pairs, strict=True))
            rows.append(
                {
                    "estimator": name,
                    "particles": kept,
                    "steps": t,
                    "update_ms_median": float(np.median(window)),
                    "update_ms_p95": float(np.percentile(window, 95)),
                    "init_ms_median": float(np.median(init_ms)),
                    "particles_live_mean": float(np.mean(counts)),
                    "update_ms_per_particle_median": float(np.median(window / counts)),
                }
            )
    return rows


def _episode_inputs(name: str, seed: int):
    """A fresh world, its scene, TacGraph with K = 16, the default tactile source, a generator.

    The default tactile source is the learned models where they are present.
    """
    from estimation.registry import make_estimator
    from estimation.tacgraph.config import TacGraphConfig
    from tacgraph_gym.tactile.source import default_tactile_source, make_tactile_source

    world = _world(name)
    scene = Scene(world.object.mesh, world.environment.mesh)
    estimator = make_estimator("tacgraph", config=TacGraphConfig(particles=POLICY_PARTICLES))
    source = make_tactile_source(default_tactile_source())
    return world, scene, estimator, source, np.random.default_rng(seed)


def _streamed_latency_s(source: LearnedTactileSource, frame: Frame) -> float:
    """Seconds from a poke's last image to its prediction, its earlier images tracked before.

    A camera streams a poke's images 40 ms apart (25 Hz), so a live pipeline tracks each as
    it arrives; what remains after the last is that image's tracking (both pads) and the
    models.
    """
    pads = (frame.left, frame.right)
    for tracker, pad in zip(source.trackers, pads, strict=True):
        tracker.reset()
        for rgb in pad.stream_rgb:
            tracker.update(rgb)
    start = time.perf_counter()
    left, right = (
        tracker.update(pad.rgb).shift_px for tracker, pad in zip(source.trackers, pads, strict=True)
    )
    source.models.predict(
        (pads[0].rgb, pads[1].rgb), source.rest_rgb, (left, right), frame.gripper_gap_m
    )
    return time.perf_counter() - start


def bench_tactile_models(name: str, repeats: int) -> dict[str, Any] | None:
    """The learned source on one object's frames (a grasp and its paper pokes per repeat).

    Medians of the three models on both pads (``predict``), of the same with the markers
    tracked from the images (three streamed frames a poke), of the latency from a poke's last
    image to its prediction (:func:`_streamed_latency_s`) and of the whole ``observe``
    (with the point cloud's de-projection); None where the models are not present.
    """
    from tacgraph_gym.tactile.learned import LearnedSourceConfig, LearnedTactileSource
    from tacgraph_gym.tactile.source import default_tactile_source, make_tactile_source

    if default_tactile_source() != "learned":
        return None
    source = make_tactile_source("learned")
    assert isinstance(source, LearnedTactileSource)  # it has predict()
    tracked = LearnedTactileSource(LearnedSourceConfig(marker_field="tracked"), source.models)
    frames = []
    from tacgraph_gym.tactile.markers import STREAM_FRAMES

    with _world(name, pad_stream_frames=STREAM_FRAMES) as world:
        for seed in range(repeats):
            frames.append(world.reset(seed=seed))
            frames += [world.poke(poke) for poke in PAPER_POKES]
    rng = np.random.default_rng(0)
    source.observe(frames[0], rng)  # the first call loads the models
    predict_s, tracked_s, latency_s, observe_s = [], [], [], []
    for frame in frames:
        start = time.perf_counter()
        source.predict(frame)
        predict_s.append(time.perf_counter() - start)
        start = time.perf_counter()
        tracked.predict(frame)
        tracked_s.append(time.perf_counter() - start)
        latency_s.append(_streamed_latency_s(tracked, frame))
        start = time.perf_counter()
        source.observe(frame, rng)
        observe_s.append(time.perf_counter() - start)
    return {
        "object": name,
        "frames": len(frames),
        "predict_ms_median": 1e3 * float(np.median(predict_s)),
        "predict_ms_p95": 1e3 * float(np.percentile(predict_s, 95)),
        "tracked_ms_median": 1e3 * float(np.median(tracked_s)),
        "tracked_ms_p95": 1e3 * float(np.percentile(tracked_s, 95)),
        "latency_ms_median": 1e3 * float(np.median(latency_s)),
        "observe_ms_median": 1e3 * float(np.median(observe_s)),
    }


def bench_policy(name: str, episodes: int, policy_name: str = "info-gain") -> dict[str, Any]:
    """A policy's time to choose a poke, median over ``episodes`` episodes of ``name``.

    Every ``next_poke`` counts, the last decision (to insert) included; the policy observes
    each tactile observation first, as the evaluation has it do (not timed).

    Args:
        name: The object.
        episodes: Grasps, seeds 0, 1, ...
        policy_name: A name :func:`policies.scripted.make_policy` knows, e.g. ``info-gain``
            or ``ppo:PATH``.
    """
    from policies.scripted import make_policy
    from tacgraph_gym.sim.poke_catalogue import CANONICAL_POKES

    choose_s, particles, pokes = [], [], []
    candidates = None
    for seed in range(episodes):
        world, scene, estimator, source, rng = _episode_inputs(name, seed)
        with world:
            policy = make_policy(policy_name)
            policy.reset(scene, rng)
            observation = source.observe(world.reset(seed=seed), rng)
            estimate = estimator.reset(scene, observation, rng)
            policy.observe(observation)
            scored = getattr(policy, "scored_particles", None)
            candidates = getattr(getattr(policy, "config", None), "candidates", CANONICAL_POKES)
            done = 0
            while True:
                if scored is not None:
                    particles.append(len(scored(estimate)[1]))
                start = time.perf_counter()
                poke = policy.next_poke(estimate, done)
                choose_s.append(time.perf_counter() - start)
                if poke is None:
                    break
                observation = source.observe(world.poke(poke), rng)
                estimate = estimator.update(observation)
                policy.observe(observation)
                done += 1
            pokes.append(done)
    return {
        "object": name,
        "policy": policy_name,
        "particles": POLICY_PARTICLES,
        "candidates": len(candidates) if candidates is not None else 0,
        "decisions": len(choose_s),
        "scored_particles_mean": float(np.mean(particles)) if particles else None,
        "choose_ms_median": 1e3 * float(np.median(choose_s)),
        "choose_ms_max": 1e3 * float(np.max(choose_s)),
        "pokes_mean": float(np.mean(pokes)),
    }


class _Stopwatch:
    """Wall time per named part of a run, summed over each part's calls, s."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def part(self, name: str) -> Iterator[None]:
        """Adds the wall time of the ``with`` block to ``name``'s."""
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start


def bench_episode(name: str, episodes: int) -> dict[str, Any]:
    """One whole ``scripted`` episode, TacGraph with K = 16, by part, median over grasps.

    The parts are the grasp, the pokes, the estimation (with the tactile source) and the
    insertion; the world's construction is left out.
    """
    runs = []
    for seed in range(episodes):
        world, scene, estimator, source, rng = _episode_inputs(name, seed)
        watch = _Stopwatch()
        with world:
            with watch.part("grasp"):
                frame = world.reset(seed=seed)
            with watch.part("estimation"):
                estimate = estimator.reset(scene, source.observe(frame, rng), rng)
            for poke in PAPER_POKES:
                with watch.part("pokes"):
                    frame = world.poke(poke)
                with watch.part("estimation"):
                    estimate = estimator.update(source.observe(frame, rng))
            with watch.part("insertion"):
                world.insert(estimate.gripper_T_object_rest)
        runs.append(watch.seconds)
    row = {"object": name, "policy": "scripted", "particles": POLICY_PARTICLES}
    for part in ("grasp", "pokes", "estimation", "insertion"):
        row[f"{part}_ms"] = 1e3 * float(np.median([run[part] for run in runs]))
    row["episode_ms"] = 1e3 * float(np.median([sum(run.values()) for run in runs]))
    return row


def bench_env(name: str, episodes: int) -> dict[str, Any]:
    """Env steps a second in the configuration ``tacgraph train`` uses.

    ``TacGraph/PegInsertionDiscrete-v0`` with :func:`policies.train.env_kwargs` at the
    defaults (learned tactile inputs where they ship, TacGraph at K = 4, no per-step
    scoring), the paper's three pokes (the third inserts); resets count in the time. One
    warm-up episode first (the compiled kernels load).
    """
    import gymnasium as gym

    from policies.train import TrainConfig, env_kwargs

    env = gym.make("TacGraph/PegInsertionDiscrete-v0", **env_kwargs(TrainConfig(object=name)))

    def episode(seed: int) -> int:
        env.reset(seed=seed)
        for step, action in enumerate(range(len(PAPER_POKES)), 1):  # the paper's pokes
            if env.step(action)[2]:
                return step
        raise RuntimeError("the env did not insert after its max_pokes")

    try:
        episode(10_000)
        start = time.perf_counter()
        steps = sum(episode(seed) for seed in range(episodes))
        seconds = time.perf_counter() - start
    finally:
        env.close()
    return {
        "object": name,
        "episodes": episodes,
        "steps": steps,
        "steps_per_s": steps / seconds,
        "episode_ms": 1e3 * seconds / episodes,
    }


def run_benchmark(config: BenchConfig, command: str | None = None) -> dict[str, Any]:
    """Times everything ``config`` asks for and returns the figures, stamped.

    Args:
        config: What to time.
        command: The command line to stamp the result with (:meth:`Stamp.collect`).

    Returns:
        A JSON-ready dict: ``stamp``, ``one_core``, ``repeats``, ``targets_ms``, ``rows`` (per
        object), ``median_over_objects``, ``tactile_models``, ``estimator``, ``policy``,
        ``episode`` and ``env`` (lists of rows, empty where not run).
    """
    from policies.scripted import make_policy

    for policy in config.policies:
        make_policy(policy)  # an unknown name or a missing model fails before the timing
    stamp = Stamp.collect(command)
    names = list(config.object_names)
    if config.one_core:
        _pin_to_one_core()
    rows = [bench_object(name, config.repeats) for name in tqdm(names, desc="bench", unit="object")]
    overall = {
        key: float(np.median([row[key] for row in rows]))
        for key in ("reset_ms", "poke_ms", "pads_ms")
    }
    tactile_rows = [
        row for row in (bench_tactile_models(name, min(config.repeats, 5)) for name in names) if row
    ]
    estimator_rows = []
    for name in config.estimators:
        estimator_rows += bench_estimator(name, particles=config.particles, steps=config.steps)
    policy_rows, episode_rows, env_rows = [], [], []
    if "tacgraph" in config.estimators:
        episodes = min(config.repeats, POLICY_EPISODES)
        policy_rows = [
            bench_policy(name, episodes, policy) for policy in config.policies for name in names
        ]
        episode_rows = [bench_episode(name, episodes) for name in names]
        env_rows = [bench_env(name, episodes) for name in names]
    return {
        "stamp": stamp.to_json(),
        "one_core": config.one_core,
        "repeats": config.repeats,
        "targets_ms": TARGETS_MS,
        "rows": rows,
        "median_over_objects": overall,
        "tactile_models": tactile_rows,
        "estimator": estimator_rows,
        "policy": policy_rows,
        "episode": episode_rows,
        "env": env_rows,
    }


def bench_markdown(result: dict[str, Any]) -> str:
    """The figures of :func:`run_benchmark` as Markdown tables under their stamp."""
    stamp = Stamp(**result["stamp"])
    parts = [
        "## TacGraph-Gym benchmark",
        "",
        f"{stamp.markdown()}. Medians over {result['repeats']} grasp(s) per object; "
        f"one core: {result['one_core']}.",
    ]
    rows = [
        [row["object"], f"{row['reset_ms']:.1f}", f"{row['poke_ms']:.1f}",
         f"{row['poke_p90_ms']:.1f}", f"{row['pads_ms']:.1f}"]
        for row in result["rows"]
    ]  # fmt: skip
    overall = result["median_over_objects"]
    rows.append(
        ["median", f"{overall['reset_ms']:.1f}", f"{overall['poke_ms']:.1f}", "",
         f"{overall['pads_ms']:.1f}"]
    )  # fmt: skip
    header = ["object", "grasp ms", "poke ms", "poke p90 ms", "pads ms"]
    parts += section("Simulator: grasp, poke, both pads", header, rows)
    if result["tactile_models"]:
        header = ["object", "frames", "predict ms", "predict p95 ms", "tracked ms",
                  "tracked p95 ms", "last-image latency ms", "observe ms"]  # fmt: skip
        rows = [
            [row["object"], str(row["frames"]), f"{row['predict_ms_median']:.1f}",
             f"{row['predict_ms_p95']:.1f}", f"{row['tracked_ms_median']:.1f}",
             f"{row['tracked_ms_p95']:.1f}", f"{row.get('latency_ms_median', float('nan')):.1f}",
             f"{row['observe_ms_median']:.1f}"]
            for row in result["tactile_models"]
        ]  # fmt: skip
        parts += section("Learned tactile models, both pads", header, rows)
    if result["estimator"]:
        header = ["estimator", "K", "T", "update ms", "p95 ms", "init ms", "live K",
                  "ms / particle"]  # fmt: skip
        rows = [
            [row["estimator"], str(row["particles"]), str(row["steps"]),
             f"{row['update_ms_median']:.1f}", f"{row['update_ms_p95']:.1f}",
             f"{row['init_ms_median']:.0f}", f"{row['particles_live_mean']:.1f}",
             f"{row['update_ms_per_particle_median']:.2f}"]
            for row in result["estimator"]
        ]  # fmt: skip
        parts += section("Estimator update by particles K and step T", header, rows)
    if result["policy"]:
        header = ["policy", "object", "K", "candidates", "scored K", "decisions", "median ms",
                  "max ms", "pokes"]  # fmt: skip
        rows = [
            [row.get("policy", "info-gain"), row["object"], str(row["particles"]),
             str(row["candidates"]),
             "—" if row["scored_particles_mean"] is None else f"{row['scored_particles_mean']:.1f}",
             str(row["decisions"]),
             f"{row['choose_ms_median']:.1f}", f"{row['choose_ms_max']:.1f}",
             f"{row['pokes_mean']:.1f}"]
            for row in result["policy"]
        ]  # fmt: skip
        parts += section("Choosing a poke", header, rows)
    if result["episode"]:
        header = ["object", "K", "grasp ms", "pokes ms", "estimation ms", "insertion ms",
                  "total ms"]  # fmt: skip
        rows = [
            [row["object"], str(row["particles"]), f"{row['grasp_ms']:.1f}",
             f"{row['pokes_ms']:.1f}", f"{row['estimation_ms']:.1f}",
             f"{row['insertion_ms']:.1f}", f"{row['episode_ms']:.1f}"]
            for row in result["episode"]
        ]  # fmt: skip
        parts += section("A scripted episode", header, rows)
    if result.get("env"):
        header = ["object", "episodes", "steps", "steps / s", "episode ms"]
        rows = [
            [row["object"], str(row["episodes"]), str(row["steps"]),
             f"{row['steps_per_s']:.2f}", f"{row['episode_ms']:.0f}"]
            for row in result["env"]
        ]  # fmt: skip
        note = (
            "TacGraph/PegInsertionDiscrete-v0 as `tacgraph train` makes it (learned tactile "
            "inputs, K = 4, no per-step scoring), the paper's three pokes, resets included."
        )
        parts += section("The env in its training configuration", header, rows, note=note)
    targets = result["targets_ms"]
    parts += [
        "",
        f"Targets: grasp <= {targets['reset_ms']:.0f} ms, poke <= {targets['poke_ms']:.0f} ms, "
        f"pads <= {targets['pads_ms']:.0f} ms, TacGraph update at K = 16 <= "
        f"{targets['update_ms_k16']:.0f} ms, info-gain choice at K = 16 <= "
        f"{targets['choose_ms_k16']:.0f} ms, a learned policy's choice <= "
        f"{targets.get('choose_ms_learned', 1.0):.0f} ms, learned models on both pads <= "
        f"{targets['tactile_models_ms']:.0f} ms, scripted episode <= "
        f"{targets['episode_ms']:.0f} ms.",
    ]
    return "\n".join(parts) + "\n"
