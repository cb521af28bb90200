"""``tacgraph scaling``: what the backends cost here, and what a big sweep would need.

Measured on this machine, as a user runs them:

- **Start-up**: starting a local Ray instance (``ray.init``), its first task (a worker
  process starting), and its shutdown.
- **Per-task overhead**: no-op tasks through :meth:`Backend.map` on Ray (a warm instance)
  and on the process pool (its start included).
- **Throughput**: one small sweep (``scripted``, TacGraph, the default tactile source, three
  pokes) with the process pool and with Ray, at one and two workers, each started afresh
  (start-up included), in episodes per minute, and the speed-up of two workers over one.
- **Per estimator**: the wall time of one such episode for each estimator, in this process.

From those, on paper, the size of a sweep of ``sweep_episodes`` episodes per estimator: its
core-hours (the episode time divided by the two-worker efficiency measured here), and the
hours it takes on clusters of a few sizes. Every figure is measured by the run that prints
it; nothing is carried over.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

from estimation.registry import ESTIMATORS
from estimation.validate import check_choice, check_positive_int
from policies.distributed.ray_runtime import import_ray, ray_session
from policies.distributed.tasks import Backend
from policies.evaluation.config import EvaluationConfig
from policies.evaluation.results import EvaluationResult
from policies.markdown import section

__all__ = ["CLUSTER_CORES", "ScalingConfig", "run_scaling", "scaling_markdown"]

#: The cluster sizes (cores) the sizing table is worked out for.
CLUSTER_CORES = (64, 256, 1024)


@dataclass(frozen=True)
class ScalingConfig:
    """What ``tacgraph scaling`` measures.

    Attributes:
        objects: The sweep's objects.
        episodes: Grasps per object of the throughput sweep (two workers need several).
        estimators: Estimators timed one episode each (for the sizing table).
        noop_tasks: No-op tasks of the per-task overhead rows.
        sweep_episodes: The sweep the sizing table is for, episodes per estimator.
        seed: The sweep's first grasp seed.

    Raises:
        ValueError: For an unknown estimator or a count that is not a positive integer.
    """

    objects: tuple[str, ...] = ("cylinder", "wrench")
    episodes: int = 10
    estimators: tuple[str, ...] = ("tacgraph", "icp", "chsel", "scope-v1", "scope-v2")
    noop_tasks: int = 200
    sweep_episodes: int = 50_000
    seed: int = 900

    def __post_init__(self) -> None:
        object.__setattr__(self, "objects", tuple(self.objects))
        object.__setattr__(self, "estimators", tuple(self.estimators))
        for name in ("episodes", "noop_tasks", "sweep_episodes"):
            check_positive_int(name, getattr(self, name))
        for name in self.estimators:
            check_choice("estimator", name, ESTIMATORS)
        if not self.objects or not self.estimators:
            raise ValueError("give at least one object and one estimator")
        self.sweep()  # the objects load (the message names the valid ones)

    def sweep(self, estimator: str = "tacgraph", episodes: int | None = None) -> EvaluationConfig:
        """The evaluation that the throughput and per-estimator rows run."""
        return EvaluationConfig(
            objects=self.objects,
            estimators=(estimator,),
            policies=("scripted",),
            episodes=self.episodes if episodes is None else episodes,
            seed=self.seed,
            workers=1,
        )


def run_scaling(config: ScalingConfig, progress: bool = True) -> dict[str, Any]:
    """Every measurement of the module docstring; JSON-ready.

    Raises:
        RuntimeError: Without Ray (the ``ray`` extra).
    """
    ray = import_ray()
    if ray.is_initialized():
        raise RuntimeError("tacgraph scaling starts its own Ray instances: run it without one")
    result: dict[str, Any] = {"config": {k: v for k, v in vars(config).items()}}
    result["startup"] = _startup()
    result["overhead"] = _overhead(config)
    result["throughput"] = _throughput(config, progress)
    result["estimators"] = _estimators(config, progress)
    return result


def _run(sweep: EvaluationConfig, progress: bool, backend: Backend) -> EvaluationResult:
    from policies.evaluation.runner import run_evaluation  # PyBullet loads with the runner

    return run_evaluation(sweep, progress=progress, backend=backend)


def _startup() -> dict[str, float]:
    start = time.perf_counter()
    with ray_session(None, num_cpus=2):
        started = time.perf_counter()
        for _ in Backend("ray", workers=1).map(int, ["1"]):
            pass
        first = time.perf_counter()
        stop = time.perf_counter()
    stopped = time.perf_counter()
    return {
        "init_s": started - start,
        "first_task_s": first - started,
        "shutdown_s": stopped - stop,
    }


def _overhead(config: ScalingConfig) -> dict[str, float]:
    items = ["1"] * config.noop_tasks
    with ray_session(None, num_cpus=2):
        for _ in Backend("ray", workers=2).map(int, items[:4]):  # the workers warm
            pass
        start = time.perf_counter()
        for _ in Backend("ray", workers=2).map(int, items):
            pass
        ray_s = time.perf_counter() - start
    start = time.perf_counter()
    for _ in Backend("process", workers=2).map(int, items):
        pass
    pool_s = time.perf_counter() - start
    return {
        "ray_ms_per_task": 1e3 * ray_s / len(items),
        "pool_ms_per_task": 1e3 * pool_s / len(items),
    }


def _throughput(config: ScalingConfig, progress: bool) -> list[dict[str, Any]]:
    rows = []
    sweep = config.sweep()
    for name, workers in (("process", 1), ("process", 2), ("ray", 1), ("ray", 2)):
        start = time.perf_counter()
        result = _run(sweep, progress, Backend(name, workers=workers))
        wall_s = time.perf_counter() - start
        episodes = len(result.episodes)
        rows.append(
            {
                "backend": name,
                "workers": workers,
                "episodes": episodes,
                "wall_s": wall_s,
                "episodes_per_min": 60.0 * episodes / wall_s,
                "mean_episode_s": sum(e.wall_s for e in result.episodes) / episodes,
            }
        )
    return rows


def _estimators(config: ScalingConfig, progress: bool) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for name in config.estimators:
        sweep = config.sweep(name, episodes=1)
        try:
            result = _run(sweep, progress, Backend("process"))
        except RuntimeError as error:  # an optional baseline's extra is missing
            rows.append({"estimator": name, "missing": str(error)})
            continue
        rows.append(
            {
                "estimator": name,
                "episodes": len(result.episodes),
                "episode_s": sum(e.wall_s for e in result.episodes) / len(result.episodes),
            }
        )
    return rows


def _efficiency(result: dict[str, Any]) -> float:
    """How fast an episode runs beside another, against alone (1.0: no slow-down).

    Ray's mean episode time at one worker over that at two. Per-episode times leave the
    runs' start-up out, which dominates a sweep this small.
    """
    mean_s = {(r["backend"], r["workers"]): r["mean_episode_s"] for r in result["throughput"]}
    return mean_s[("ray", 1)] / mean_s[("ray", 2)]


def scaling_markdown(result: dict[str, Any], stamp_line: str) -> str:
    """The scaling page: the measurements, then the sizing worked out from them."""
    config = result["config"]
    startup, overhead = result["startup"], result["overhead"]
    lines = ["## TacGraph-Gym scaling: the process pool and Ray", "", stamp_line + "."]
    lines += section(
        "Start-up and per-task overhead",
        ["what", "time"],
        [
            ["`ray.init` of a local instance (2 CPUs)", f"{startup['init_s']:.2f} s"],
            ["its first task (a worker process starts)", f"{startup['first_task_s']:.2f} s"],
            ["`ray.shutdown`", f"{startup['shutdown_s']:.2f} s"],
            ["a Ray task, warm instance, 2 in flight", f"{overhead['ray_ms_per_task']:.2f} ms"],
            [
                "a process-pool task, 2 processes, their start included",
                f"{overhead['pool_ms_per_task']:.2f} ms",
            ],
        ],
        note=f"No-op tasks, {config['noop_tasks']} per row.",
    )
    efficiency = _efficiency(result)
    lines += section(
        "Throughput of one sweep",
        ["backend", "workers", "episodes", "wall s", "episodes / min", "mean episode s"],
        [
            [
                row["backend"],
                str(row["workers"]),
                str(row["episodes"]),
                f"{row['wall_s']:.1f}",
                f"{row['episodes_per_min']:.1f}",
                f"{row['mean_episode_s']:.2f}",
            ]  # fmt: skip
            for row in result["throughput"]
        ],
        note=(
            f"`scripted`, TacGraph, three pokes, the default tactile source, on "
            f"{', '.join(config['objects'])}, {config['episodes']} grasps each (seeds "
            f"{config['seed']}–{config['seed'] + config['episodes'] - 1}); each run started "
            "afresh, as from the command line, so its start-up is in its wall time. An "
            "episode's own time (the last column) leaves the start-up out: beside a second "
            f"Ray worker an episode runs at {efficiency:.0%} of its speed alone, as this "
            "machine's two cores slow each other down; that is the efficiency the sizing "
            "below uses."
        ),
    )
    lines += _sizing(result, efficiency)
    return "\n".join(lines) + "\n"


def _sizing(result: dict[str, Any], efficiency: float) -> list[str]:
    episodes = result["config"]["sweep_episodes"]
    header = ["estimator", "episode s (one core)", "core-hours"]
    header += [f"hours on {cores} cores" for cores in CLUSTER_CORES]
    rows = []
    for row in result["estimators"]:
        if "missing" in row:
            reason = "not measured: cannot be loaded here (the JSON has the error)"
            rows.append([row["estimator"], reason, *[""] * (1 + len(CLUSTER_CORES))])
            continue
        core_hours = episodes * row["episode_s"] / efficiency / 3600.0
        rows.append(
            [row["estimator"], f"{row['episode_s']:.1f}", f"{core_hours:,.0f}"]
            + [f"{core_hours / cores:.2f}" for cores in CLUSTER_CORES]
        )
    return section(
        f"A sweep of {episodes:,} episodes per estimator, on paper",
        header,
        rows,
        note=(
            "Core-hours: the episode time measured here alone on a core (one episode per "
            "estimator on each object of the sweep above) times the episodes, divided by the "
            "efficiency above. The hours assume one Ray task per core (`--workers` set to the "
            "cluster's cores) and that efficiency holding on every node; start-up (seconds) "
            "and the per-task overhead (milliseconds against episodes of seconds) do not "
            "count at this size."
        ),
    )
