"""``tacgraph bench``: how long the hot paths take, median over repeats, on one core.

Rows (this grows with later issues): a grasp (``TactileWorld.reset``, which includes
rendering the t = 0 pads), a poke (``TactileWorld.poke``: approach, settle, observe,
retract), and rendering both pads alone; the estimator's update by K and T (TacGraph by K,
the baselines with their own particle settings); the time the
``info-gain`` policy takes to choose a poke (TacGraph, K = 16); and a whole episode
(grasp, pokes, estimation, insertion: ``scripted``, TacGraph, K = 16).
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from tqdm import tqdm

from estimation.geometry.se3 import invert_pose
from tacgraph_gym.sim.objects import OBJECT_NAMES
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.sim.world import TactileWorld, WorldConfig

#: The issues' targets, ms.
TARGETS_MS = {
    "reset_ms": 200.0,
    "poke_ms": 100.0,
    "pads_ms": 20.0,
    "update_ms_k16": 20.0,
    "choose_ms_k16": 30.0,
    "tactile_models_ms": 10.0,
    "episode_ms": 1000.0,
}
#: Particles of the policy and episode rows, and at most this many episodes per object.
POLICY_PARTICLES = 16
POLICY_EPISODES = 3
#: Particle counts and step windows (updates T-2..T+2) of the estimator rows.
ESTIMATOR_PARTICLES = (1, 4, 16, 64)
ESTIMATOR_STEPS = (1, 3, 10, 30)


def machine_description() -> str:
    """CPU model, core count and Python, for the README's figures."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def _pin_to_one_core() -> None:
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})


def bench_object(name: str, repeats: int) -> dict:
    """Median timings for one object over ``repeats`` grasps and their paper pokes."""
    reset_s, poke_s, pads_s = [], [], []
    with TactileWorld(WorldConfig(object=name)) as world:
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


def _observations(name: str, steps: int, seed: int):
    """The scene and ``steps + 1`` oracle observations of one grasp poked again and again
    (the paper's three pokes in turn), so every K sees the same inputs.
    """
    from estimation.interface import Scene
    from tacgraph_gym.tactile.source import OracleTactileSource

    source = OracleTactileSource()
    rng = np.random.default_rng(seed)
    with TactileWorld(WorldConfig(object=name)) as world:
        scene = Scene(world.object.mesh, world.environment.mesh)
        observations = [source.observe(world.reset(seed=seed), rng)]
        for step in range(steps):
            observations.append(source.observe(world.poke(PAPER_POKES[step % 3]), rng))
    return scene, observations


def bench_estimator(
    name: str = "tacgraph",
    object_name: str = "rectangle",
    particles=ESTIMATOR_PARTICLES,
    steps=ESTIMATOR_STEPS,
    episodes: int = 2,
) -> list[dict]:
    """Update time by particle count K and step T: rows of the issue's format.

    TacGraph runs once per K in ``particles``; every other estimator runs once, with its own
    particle settings (its defaults), and its rows report the particle count it kept.

    Each row also gives how many particles an update at that step works on (those with a
    finite cost before it: TacGraph retires hopeless and duplicate ones) and the update
    time divided by that count. iSAM2 promises an update whose cost does not grow with T;
    where particles retire, the total falls, and the time per particle shows what iSAM2
    itself costs (plus, with step control, the LM redos, which are per step).
    """
    from estimation.registry import make_estimator
    from estimation.tacgraph.estimator import TacGraphConfig

    horizon = max(steps) + 2
    inputs = [_observations(object_name, horizon, seed) for seed in range(episodes)]
    # One untimed episode first: the first use in a process loads the compiled SDF kernels
    # (numba's disk cache, ~0.3 s) and builds the SDF grids, once per process, not per reset.
    scene, observations = inputs[0]
    warm_up = make_estimator(name)
    warm_up.reset(scene, observations[0], np.random.default_rng(0))
    warm_up.update(observations[1])
    rows = []
    for count in particles if name == "tacgraph" else [None]:
        # Step -> (update ms, particles it worked on) of each episode.
        per_step: dict[int, list[tuple[float, int]]] = {t: [] for t in range(1, horizon + 1)}
        init_ms = []
        for scene, observations in inputs:
            kwargs = {"config": TacGraphConfig(particles=count)} if name == "tacgraph" else {}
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
    """A fresh world, TacGraph with K = 16, the default tactile source (the learned models
    where present) and a generator.
    """
    from estimation.interface import Scene
    from estimation.registry import make_estimator
    from estimation.tacgraph.estimator import TacGraphConfig
    from tacgraph_gym.tactile.source import default_tactile_source, make_tactile_source

    world = TactileWorld(WorldConfig(object=name))
    scene = Scene(world.object.mesh, world.environment.mesh)
    estimator = make_estimator("tacgraph", config=TacGraphConfig(particles=POLICY_PARTICLES))
    source = make_tactile_source(default_tactile_source())
    return world, scene, estimator, source, np.random.default_rng(seed)


def bench_tactile_models(name: str, repeats: int) -> dict | None:
    """The learned source on one object's frames (a grasp and its paper pokes per repeat):
    the three models on both pads (``predict``), and the whole ``observe`` (with the point
    cloud's de-projection), medians. None where the models are not present.
    """
    from tacgraph_gym.tactile.source import default_tactile_source, make_tactile_source

    if default_tactile_source() != "learned":
        return None
    source = make_tactile_source("learned")
    frames = []
    with TactileWorld(WorldConfig(object=name)) as world:
        for seed in range(repeats):
            frames.append(world.reset(seed=seed))
            frames += [world.poke(poke) for poke in PAPER_POKES]
    rng = np.random.default_rng(0)
    source.observe(frames[0], rng)  # the first call loads the models
    predict_s, observe_s = [], []
    for frame in frames:
        start = time.perf_counter()
        source.predict(frame)
        predict_s.append(time.perf_counter() - start)
        start = time.perf_counter()
        source.observe(frame, rng)
        observe_s.append(time.perf_counter() - start)
    return {
        "object": name,
        "frames": len(frames),
        "predict_ms_median": 1e3 * float(np.median(predict_s)),
        "predict_ms_p95": 1e3 * float(np.percentile(predict_s, 95)),
        "observe_ms_median": 1e3 * float(np.median(observe_s)),
    }


def bench_policy(name: str, episodes: int) -> dict:
    """The ``info-gain`` policy's time to choose a poke (``next_poke``, the last decision,
    to insert, included), median over every decision of ``episodes`` episodes.
    """
    from policies.info_gain import InfoGainPolicy

    choose_s, particles, pokes = [], [], []
    for seed in range(episodes):
        world, scene, estimator, source, rng = _episode_inputs(name, seed)
        with world:
            policy = InfoGainPolicy()
            policy.reset(scene, rng)
            estimate = estimator.reset(scene, source.observe(world.reset(seed=seed), rng), rng)
            done = 0
            while True:
                particles.append(len(policy.scored_particles(estimate)[1]))
                start = time.perf_counter()
                poke = policy.next_poke(estimate, done)
                choose_s.append(time.perf_counter() - start)
                if poke is None:
                    break
                estimate = estimator.update(source.observe(world.poke(poke), rng))
                done += 1
            pokes.append(done)
    return {
        "object": name,
        "policy": InfoGainPolicy.name,
        "particles": POLICY_PARTICLES,
        "candidates": len(policy.config.candidates),
        "decisions": len(choose_s),
        "scored_particles_mean": float(np.mean(particles)),
        "choose_ms_median": 1e3 * float(np.median(choose_s)),
        "choose_ms_max": 1e3 * float(np.max(choose_s)),
        "pokes_mean": float(np.mean(pokes)),
    }


class _Stopwatch:
    """Wall time per named part of a run, summed over each part's calls, s."""

    def __init__(self):
        self.seconds: dict[str, float] = {}

    @contextmanager
    def part(self, name: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start


def bench_episode(name: str, episodes: int) -> dict:
    """One whole ``scripted`` episode, TacGraph with K = 16, by part (grasp; pokes;
    estimation, with the tactile source; insertion), median over ``episodes`` grasps (the
    world's construction left out).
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


def run_benchmark(
    objects: list[str],
    repeats: int = 10,
    json_path: str | None = None,
    one_core: bool = True,
    estimators: list[str] | None = ("tacgraph",),
    particles=ESTIMATOR_PARTICLES,
    steps=ESTIMATOR_STEPS,
) -> dict:
    """Times every object, prints a table, optionally writes JSON; returns the result."""
    if repeats < 1:
        raise ValueError(f"--repeats must be at least 1, got {repeats}")
    if not steps or min(steps) < 1 or not particles or min(particles) < 1:
        raise ValueError(f"--steps and --particles must be positive, got {steps}, {particles}")
    names = list(OBJECT_NAMES) if objects in (["all"], []) else objects
    if one_core:
        _pin_to_one_core()
    rows = [bench_object(name, repeats) for name in tqdm(names, desc="bench", unit="object")]
    overall = {
        key: float(np.median([row[key] for row in rows]))
        for key in ("reset_ms", "poke_ms", "pads_ms")
    }
    tactile_rows = [
        row for row in (bench_tactile_models(name, min(repeats, 5)) for name in names) if row
    ]
    estimator_rows = []
    for name in estimators or []:
        estimator_rows += bench_estimator(name, particles=particles, steps=steps)
    policy_rows, episode_rows = [], []
    if "tacgraph" in (estimators or []):
        episodes = min(repeats, POLICY_EPISODES)
        policy_rows = [bench_policy(name, episodes) for name in names]
        episode_rows = [bench_episode(name, episodes) for name in names]
    result = {
        "machine": machine_description(),
        "date": datetime.date.today().isoformat(),
        "one_core": one_core,
        "repeats": repeats,
        "targets_ms": TARGETS_MS,
        "rows": rows,
        "median_over_objects": overall,
        "tactile_models": tactile_rows,
        "estimator": estimator_rows,
        "policy": policy_rows,
        "episode": episode_rows,
    }
    print(f"{'object':<20}{'grasp ms':>10}{'poke ms':>10}{'poke p90':>10}{'pads ms':>10}")
    for row in rows:
        print(
            f"{row['object']:<20}{row['reset_ms']:>10.1f}{row['poke_ms']:>10.1f}"
            f"{row['poke_p90_ms']:>10.1f}{row['pads_ms']:>10.1f}"
        )
    print(
        f"{'median':<20}{overall['reset_ms']:>10.1f}{overall['poke_ms']:>10.1f}{'':>10}"
        f"{overall['pads_ms']:>10.1f}"
    )
    if tactile_rows:
        print(
            f"\n{'learned models':<20}{'frames':>7}{'predict ms':>12}{'p95 ms':>9}"
            f"{'observe ms':>12}"
        )
        for row in tactile_rows:
            print(
                f"{row['object']:<20}{row['frames']:>7}{row['predict_ms_median']:>12.1f}"
                f"{row['predict_ms_p95']:>9.1f}{row['observe_ms_median']:>12.1f}"
            )
    if estimator_rows:
        print(
            f"\n{'estimator':<12}{'K':>4}{'T':>5}{'update ms':>11}{'p95 ms':>9}{'init ms':>9}"
            f"{'live K':>8}{'ms / particle':>15}"
        )
        for row in estimator_rows:
            print(
                f"{row['estimator']:<12}{row['particles']:>4}{row['steps']:>5}"
                f"{row['update_ms_median']:>11.1f}{row['update_ms_p95']:>9.1f}"
                f"{row['init_ms_median']:>9.0f}{row['particles_live_mean']:>8.1f}"
                f"{row['update_ms_per_particle_median']:>15.2f}"
            )
    if policy_rows:
        print(
            f"\n{'info-gain choose':<20}{'K':>4}{'cands':>7}{'scored K':>10}{'decisions':>11}"
            f"{'median ms':>11}{'max ms':>9}{'pokes':>7}"
        )
        for row in policy_rows:
            print(
                f"{row['object']:<20}{row['particles']:>4}{row['candidates']:>7}"
                f"{row['scored_particles_mean']:>10.1f}{row['decisions']:>11}"
                f"{row['choose_ms_median']:>11.1f}{row['choose_ms_max']:>9.1f}"
                f"{row['pokes_mean']:>7.1f}"
            )
    if episode_rows:
        print(
            f"\n{'scripted episode':<20}{'K':>4}{'grasp ms':>10}{'pokes ms':>10}"
            f"{'estim. ms':>11}{'insert ms':>11}{'total ms':>10}"
        )
        for row in episode_rows:
            print(
                f"{row['object']:<20}{row['particles']:>4}{row['grasp_ms']:>10.1f}"
                f"{row['pokes_ms']:>10.1f}{row['estimation_ms']:>11.1f}"
                f"{row['insertion_ms']:>11.1f}{row['episode_ms']:>10.1f}"
            )
    targets = TARGETS_MS
    print(
        f"targets: grasp <= {targets['reset_ms']:.0f} ms, poke <= {targets['poke_ms']:.0f} ms, "
        f"pads <= {targets['pads_ms']:.0f} ms, TacGraph update at K = 16 <= "
        f"{targets['update_ms_k16']:.0f} ms, info-gain choice at K = 16 <= "
        f"{targets['choose_ms_k16']:.0f} ms, learned models on both pads <= "
        f"{targets['tactile_models_ms']:.0f} ms"
    )
    print(f"machine: {result['machine']}; one core: {one_core}; {result['date']}")
    if json_path:
        path = Path(json_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=2) + "\n")
    return result
