"""``tacgraph soak``: many env episodes in one process, watching memory, files and values.

A long training run makes hundreds of thousands of episodes in one process; a leak of a
megabyte an episode, a file descriptor left open, or a NaN that appears once in a thousand
observations would each end it. The soak runs episodes with uniformly random actions (from
a seeded generator) over every built-in object, one env per object in turn, and records the
process's resident memory and open file descriptors after each episode, and every
non-finite value in an observation or a reward; then it creates and closes envs in a loop.
The slow tests hold its figures to bounds; the docs print them.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from estimation.tacgraph.config import TacGraphConfig
from estimation.validate import check_int
from tacgraph_gym.sim.objects import OBJECT_NAMES

__all__ = ["SoakConfig", "SoakResult", "run_soak", "soak_markdown"]


@dataclass(frozen=True)
class SoakConfig:
    """What a soak runs.

    Attributes:
        episodes: Episodes in all, spread over the built-in objects in turn.
        cycles: Create/close cycles of one env afterwards.
        seed: Seeds the actions and the episodes.
    """

    episodes: int = 300
    cycles: int = 50
    seed: int = 0

    def __post_init__(self) -> None:
        check_int("--episodes", self.episodes, 1)
        check_int("--cycles", self.cycles, 0)
        check_int("--seed", self.seed, 0)


@dataclass(frozen=True)
class SoakResult:
    """What a soak measured.

    Attributes:
        episodes: Episodes run (over ``objects``, in turn).
        steps: Env steps in them.
        objects: The objects, one env each.
        rss_mb: (episodes,) resident memory after each episode, MB.
        fds: (episodes,) open file descriptors after each episode.
        non_finite: Observations or rewards holding NaN or inf.
        warm_up: Episodes counted as warm-up (the first full round, and at least 10).
        cycles: Create/close cycles run after the episodes.
        cycle_rss_mb: Resident memory before and after the cycles, MB.
        cycle_fds: Open file descriptors before and after the cycles.
    """

    episodes: int
    steps: int
    objects: tuple[str, ...]
    rss_mb: np.ndarray
    fds: np.ndarray
    non_finite: int
    warm_up: int
    cycles: int
    cycle_rss_mb: tuple[float, float]
    cycle_fds: tuple[int, int]

    @property
    def growth_after_warm_up(self) -> float:
        """Relative growth of resident memory from the end of the warm-up to the end."""
        start = float(self.rss_mb[self.warm_up - 1])
        return float(np.max(self.rss_mb[self.warm_up :])) / start - 1.0


def _rss_mb() -> float:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in /proc/self/status (the soak needs Linux)")


def _fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def _finite(observation: dict[str, np.ndarray], reward: float) -> bool:
    return bool(np.isfinite(reward)) and all(
        np.all(np.isfinite(value)) for value in observation.values()
    )


def run_soak(config: SoakConfig = SoakConfig()) -> SoakResult:
    """Runs the soak (module docstring) with the oracle source and K = 2 particles."""
    episodes, cycles, seed = config.episodes, config.cycles, config.seed
    kwargs: dict[str, Any] = {
        "tactile": "oracle",
        "estimator_kwargs": {"config": TacGraphConfig(particles=2)},
    }
    rng = np.random.default_rng(seed)
    envs = [gym.make("TacGraph/PegInsertion-v0", object=name, **kwargs) for name in OBJECT_NAMES]
    rss, fds, steps, non_finite = [], [], 0, 0
    try:
        for episode in range(episodes):
            env = envs[episode % len(envs)]
            observation, _ = env.reset(seed=int(rng.integers(2**31)))
            non_finite += not _finite(observation, 0.0)
            done = False
            while not done:
                action = rng.uniform(-1.0, 1.0, env.action_space.shape).astype(np.float32)
                observation, reward, done, truncated, _ = env.step(action)
                done = done or truncated
                steps += 1
                non_finite += not _finite(observation, float(reward))
            rss.append(_rss_mb())
            fds.append(_fds())
    finally:
        for env in envs:
            env.close()
    before = (_rss_mb(), _fds())
    for cycle in range(cycles):
        env = gym.make("TacGraph/PegInsertion-v0", object=OBJECT_NAMES[cycle % 6], **kwargs)
        env.reset(seed=cycle)
        env.close()
    return SoakResult(
        episodes=episodes,
        steps=steps,
        objects=OBJECT_NAMES,
        rss_mb=np.array(rss),
        fds=np.array(fds),
        non_finite=non_finite,
        warm_up=min(episodes, max(10, len(OBJECT_NAMES))),
        cycles=cycles,
        cycle_rss_mb=(before[0], _rss_mb()),
        cycle_fds=(before[1], _fds()),
    )


def soak_markdown(result: SoakResult, stamp_line: str) -> str:
    """The soak's figures as a Markdown section under ``stamp_line``."""
    rss, fds = result.rss_mb, result.fds
    warm = result.warm_up
    rows = [
        ("episodes, steps", f"{result.episodes}, {result.steps}"),
        ("objects", ", ".join(result.objects)),
        ("memory after episode 1 / warm-up / last, MB",
         f"{rss[0]:.0f} / {rss[warm - 1]:.0f} / {rss[-1]:.0f}"),
        ("largest growth after the warm-up", f"{100 * result.growth_after_warm_up:.1f} %"),
        ("file descriptors (min-max)", f"{fds.min()}-{fds.max()}"),
        ("observations or rewards with NaN or inf", str(result.non_finite)),
        (f"{result.cycles} create/close cycles: memory, MB",
         f"{result.cycle_rss_mb[0]:.0f} -> {result.cycle_rss_mb[1]:.0f}"),
        (f"{result.cycles} create/close cycles: file descriptors",
         f"{result.cycle_fds[0]} -> {result.cycle_fds[1]}"),
    ]  # fmt: skip
    lines = ["## Soak", "", stamp_line, "", "| figure | value |", "|---|---|"]
    lines += [f"| {name} | {value} |" for name, value in rows]
    return "\n".join(lines) + "\n"
