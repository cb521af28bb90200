"""``tacgraph report``: one result from the results files of several runs.

A sweep too big for one machine is split into runs (by object, estimator, policy, budget,
clearance, regime or seed range), each written with ``tacgraph evaluate --json``, on any
backend or machine. :func:`merge_results` puts them back together into the result that one
run of the whole sweep would have given, and refuses, saying exactly why, where it cannot:

- **What must agree**: the package version, the tactile source and the oracle's noise. Runs of
  another version or sensor measure something else.
- **The grid**: the merged axes are the union of the runs' (in the order first met), and
  together the runs must fill it: every object × regime × clearance × budget × estimator ×
  policy × seed exactly once. Missing episodes are named.
- **Overlaps**: an episode in two runs must be the same episode (every field but its
  timings and its thumbnail); it is kept once. Different figures for the same episode mean
  different code or machines, and are refused.
- **Seeds**: the union of the runs' seed ranges must be one range without gaps.
- **best-fixed** chooses its sequence over all the grasps of its run, so its runs may be split
  by anything but the seed range.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from policies.evaluation.config import BEST_FIXED, EvaluationConfig, object_label
from policies.evaluation.results import EpisodeResult, EvaluationResult
from policies.stamp import Stamp

__all__ = ["load_result", "merge_results"]

#: The axes a sweep is split along, as EvaluationConfig fields.
_AXES = ("objects", "regimes", "clearances_mm", "budgets", "estimators", "policies")
#: Fields every run must share.
_SHARED = (
    "tactile", "oracle_noise", "sensor_band", "marker_field", "simulate_return", "rngs_by_policy",
)  # fmt: skip


def load_result(path: str | os.PathLike) -> EvaluationResult:
    """A results file of ``tacgraph evaluate --json`` (or ``report --json``).

    Raises:
        FileNotFoundError: For a missing file.
        ValueError: For a file that is not one, naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no results file {path}")
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise ValueError(f"cannot read {path}: {error}") from error
    try:
        return EvaluationResult.from_json(json.loads(text))
    except (json.JSONDecodeError, UnicodeDecodeError, ValueError) as error:
        hint = " (a .partial.jsonl journal completes with evaluate --resume)" * path.name.endswith(
            ".jsonl"
        )
        raise ValueError(
            f"{path} is not a results file of tacgraph evaluate --json: {error}{hint}"
        ) from error


def merge_results(
    runs: Sequence[tuple[str, EvaluationResult]], stamp: Stamp | None = None
) -> EvaluationResult:
    """The one result of several runs (see the module docstring).

    Args:
        runs: (name, result) per run; the names (file paths) are what the errors cite.
        stamp: The merged result's stamp (:meth:`Stamp.collect` of the report command when
            None).

    Raises:
        ValueError: Where the runs cannot be merged, saying how they differ.
    """
    if not runs:
        raise ValueError("give at least one results file")
    _check_shared(runs)
    first = runs[0][1].config
    axes: dict[str, list[Any]] = {axis: [] for axis in _AXES}
    labels: list[str] = []
    for _, result in runs:
        for axis in _AXES:
            for value in getattr(result.config, axis):
                if axis == "objects":
                    label = object_label(value)
                    if label not in labels:
                        labels.append(label)
                        axes[axis].append(value)
                elif value not in axes[axis]:
                    axes[axis].append(value)
    seed, episodes = _seed_range(runs)
    fields: dict[str, Any] = {axis: tuple(values) for axis, values in axes.items()}
    config = dataclasses.replace(first, **fields, seed=seed, episodes=episodes, check_files=False)
    merged = _episodes(runs)
    _check_filled(config, labels, merged)
    order = {key: index for index, key in enumerate(_grid(config, labels))}
    kept = sorted(merged.values(), key=lambda episode: order[_key(episode)])
    return EvaluationResult(
        config=config,
        episodes=tuple(kept),
        wall_s=sum(result.wall_s for _, result in runs),
        stamp=stamp or Stamp.collect(),
        sources=tuple(result.stamp for _, result in runs),
    )


def _check_shared(runs: Sequence[tuple[str, EvaluationResult]]) -> None:
    """ValueError where a run's version, tactile source or oracle noise differs from the first's."""
    name0, result0 = runs[0]
    for name, result in runs[1:]:
        differ = [
            f"{field}: {getattr(result0.config, field)!r} in {name0}, "
            f"{getattr(result.config, field)!r} in {name}"
            for field in _SHARED
            if getattr(result0.config, field) != getattr(result.config, field)
        ]
        if result.stamp.version != result0.stamp.version:
            differ.append(
                f"tacgraph-gym version: {result0.stamp.version} in {name0}, "
                f"{result.stamp.version} in {name}"
            )
        if differ:
            raise ValueError("the runs' configurations disagree: " + "; ".join(differ))


def _seed_range(runs: Sequence[tuple[str, EvaluationResult]]) -> tuple[int, int]:
    """The first seed and the count of the runs' seeds together; ValueError for a gap."""
    seeds: set[int] = set()
    for _, result in runs:
        seeds.update(range(result.config.seed, result.config.seed + result.config.episodes))
    low, high = min(seeds), max(seeds)
    missing = sorted(set(range(low, high + 1)) - seeds)
    if missing:
        raise ValueError(
            f"the runs' grasp seeds leave a gap: {_ranges(missing)} are in none of them "
            f"(they cover {_ranges(sorted(seeds))}); run those seeds too, or merge fewer files"
        )
    ranges = {
        (result.config.seed, result.config.episodes)
        for _, result in runs
        if BEST_FIXED in result.config.policies
    }
    if len(ranges) > 1:
        raise ValueError(
            "best-fixed runs of different seed ranges cannot be merged: it chooses its sequence "
            "over all the grasps of a run; split a best-fixed sweep by object, not by seed"
        )
    return low, high - low + 1


def _ranges(values: list[int]) -> str:
    """Sorted ``[1, 2, 3, 7]`` as ``1–3, 7``."""
    parts = []
    start = previous = values[0]
    for value in [*values[1:], None]:
        if value is not None and value == previous + 1:
            previous = value
            continue
        parts.append(f"{start}–{previous}" if previous != start else f"{start}")
        if value is not None:
            start = previous = value
    return ", ".join(parts)


def _key(episode: EpisodeResult) -> tuple:
    return (episode.object, episode.regime, episode.clearance_mm, episode.budget,
            episode.estimator, episode.policy, episode.seed)  # fmt: skip


def _grid(config: EvaluationConfig, labels: list[str]) -> list[tuple]:
    """Every episode key of the merged config, in the result's order."""
    return [
        (label, regime, clearance, budget, estimator, policy, seed)
        for label in labels
        for regime in config.regimes
        for clearance in config.clearances_mm
        for budget in config.budgets
        for estimator in config.estimators
        for policy in config.policies
        for seed in range(config.seed, config.seed + config.episodes)
    ]


def _episodes(runs: Sequence[tuple[str, EvaluationResult]]) -> dict[tuple, EpisodeResult]:
    """Every episode once, by key; ValueError for two runs that disagree on one."""
    kept: dict[tuple, tuple[str, EpisodeResult]] = {}
    for name, result in runs:
        for episode in result.episodes:
            key = _key(episode)
            if key not in kept:
                kept[key] = (name, episode)
                continue
            other_name, other = kept[key]
            theirs, ours = other.figures(), episode.figures()
            if theirs != ours:
                fields = sorted(field for field in ours if ours[field] != theirs[field])
                raise ValueError(
                    f"{other_name} and {name} disagree on the episode {_describe(key)} "
                    f"({', '.join(fields)} differ): they were made by different code or "
                    "settings; merge one of them"
                )
    return {key: episode for key, (_, episode) in kept.items()}


def _describe(key: tuple) -> str:
    names = ("object", "regime", "clearance_mm", "budget", "estimator", "policy", "seed")
    return ", ".join(f"{name}={value}" for name, value in zip(names, key, strict=True))


def _check_filled(
    config: EvaluationConfig, labels: list[str], episodes: dict[tuple, EpisodeResult]
) -> None:
    """ValueError naming the episodes of the merged grid that no run holds."""
    missing = [key for key in _grid(config, labels) if key not in episodes]
    if missing:
        shown = "; ".join(_describe(key) for key in missing[:3])
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        raise ValueError(
            f"the runs do not fill the grid of their objects, regimes, clearances, budgets, "
            f"estimators, policies and seeds together: {len(missing)} episodes are in none of "
            f"them ({shown}{more}); run those too, or merge runs that cover the same grid"
        )
