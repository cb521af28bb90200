"""``tacgraph agreement``: a faster path against the full one, on the same grasps.

A faster path of the simulator or the estimator must give the same insertion outcome and the
same estimate as the full path. Two ``evaluate --json`` runs of the same grasps, one with the
full path (e.g. ``--simulate-return``) and one without, are paired episode by episode (object,
estimator, regime, policy, seed, budget and clearance), and the page gives, per object and in
all:

- how often the insertion's outcome agrees, and where not, which path inserted;
- how often the policies chose the same pokes;
- the final ADD of each path and their difference (median, 95th percentile, largest), and the
  share of episodes whose final estimates agree to within :data:`SAME_ADD_MM`;
- the mean episode's wall time of each, and the speed-up.

Only the results files' JSON is read.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from policies.evaluation.results import EpisodeResult, EvaluationResult
from policies.markdown import section

__all__ = ["SAME_ADD_MM", "agreement_markdown", "compare_runs"]

#: Final ADDs closer than this, mm, count as the same estimate.
SAME_ADD_MM = 0.1
#: Config fields that may differ between the two runs: the path compared, and how it ran.
_MAY_DIFFER = ("simulate_return", "workers")


def _key(episode: EpisodeResult) -> tuple:
    return (
        episode.object, episode.estimator, episode.regime, episode.policy, episode.seed,
        episode.budget, episode.clearance_mm,
    )  # fmt: skip


def _check_comparable(full: EvaluationResult, fast: EvaluationResult) -> None:
    """ValueError where the two runs are not of the same grasps and settings."""
    one, other = dataclasses.asdict(full.config), dataclasses.asdict(fast.config)
    differ = [
        f"{name}: {one[name]!r} against {other[name]!r}"
        for name in one
        if name not in _MAY_DIFFER and one[name] != other[name]
    ]
    if differ:
        raise ValueError(
            "agreement compares two runs of the same grasps and settings but the path; these "
            "differ in " + "; ".join(differ)
        )


def _figures(pairs: list[tuple[EpisodeResult, EpisodeResult]]) -> dict[str, Any]:
    """The figures of one group of paired (full, fast) episodes."""
    full_add = np.array([full.final_add_mm for full, _ in pairs])
    fast_add = np.array([fast.final_add_mm for _, fast in pairs])
    difference = np.abs(full_add - fast_add)
    both_known = [
        (a.inserted, b.inserted) for a, b in pairs if None not in (a.inserted, b.inserted)
    ]
    return {
        "episodes": len(pairs),
        "outcome_agrees": float(np.mean([a == b for a, b in both_known])) if both_known else 1.0,
        "inserted_full": int(sum(bool(a) for a, _ in both_known)),
        "inserted_fast": int(sum(bool(b) for _, b in both_known)),
        "only_full": int(sum(bool(a) and not b for a, b in both_known)),
        "only_fast": int(sum(bool(b) and not a for a, b in both_known)),
        "same_pokes": float(np.mean([a.pokes == b.pokes for a, b in pairs])),
        "same_estimate": float(np.mean(difference < SAME_ADD_MM)),
        "add_full_mm": float(np.mean(full_add)),
        "add_fast_mm": float(np.mean(fast_add)),
        "add_difference_mm": (
            float(np.median(difference)),
            float(np.percentile(difference, 95)),
            float(difference.max()),
        ),
        "wall_full_s": float(np.mean([a.wall_s for a, _ in pairs])),
        "wall_fast_s": float(np.mean([b.wall_s for _, b in pairs])),
    }


def compare_runs(full: EvaluationResult, fast: EvaluationResult) -> dict[str, Any]:
    """Pairs the runs' episodes and returns the figures, per object and in all.

    Raises:
        ValueError: Where the runs differ in more than the path, or share no episode.
    """
    _check_comparable(full, fast)
    fast_by_key = {_key(episode): episode for episode in fast.episodes}
    pairs = [(e, fast_by_key[_key(e)]) for e in full.episodes if _key(e) in fast_by_key]
    if not pairs:
        raise ValueError("the two runs share no episode (object, policy, seed, budget)")
    objects = list(dict.fromkeys(full.object for full, _ in pairs))
    return {
        "full_path": {name: getattr(full.config, name) for name in _MAY_DIFFER},
        "fast_path": {name: getattr(fast.config, name) for name in _MAY_DIFFER},
        "unpaired": len(full.episodes) + len(fast.episodes) - 2 * len(pairs),
        "objects": {
            name: _figures([pair for pair in pairs if pair[0].object == name]) for name in objects
        },
        "all": _figures(pairs),
        "config": dataclasses.asdict(full.config),
    }


def agreement_markdown(result: dict[str, Any], stamp_line: str) -> str:
    """The page: one row per object, then all of them."""
    config = result["config"]
    lines = ["## A faster path against the full one, on the same grasps", "", stamp_line + ".", ""]
    lines.append(
        f"Full path {result['full_path']}, fast path {result['fast_path']}; policies "
        f"{', '.join(config['policies'])}, budgets {', '.join(map(str, config['budgets']))}, "
        f"{config['episodes']} grasps an object from seed {config['seed']}, "
        f"{config['tactile']} tactile inputs. Same estimate: final ADDs within "
        f"{SAME_ADD_MM} mm. Episodes paired: {result['all']['episodes']} "
        f"(unpaired: {result['unpaired']})."
    )
    header = ["object", "episodes", "outcome agrees", "inserted full / fast", "full only",
              "fast only", "same pokes", "same estimate", "final ADD full / fast mm",
              "ΔADD median / p95 / max mm", "episode s full / fast"]  # fmt: skip
    rows = []
    for name, row in [*result["objects"].items(), ("all", result["all"])]:
        median, p95, largest = row["add_difference_mm"]
        rows.append(
            [name, str(row["episodes"]), f"{100 * row['outcome_agrees']:.1f}%",
             f"{row['inserted_full']} / {row['inserted_fast']}", str(row["only_full"]),
             str(row["only_fast"]), f"{100 * row['same_pokes']:.1f}%",
             f"{100 * row['same_estimate']:.1f}%",
             f"{row['add_full_mm']:.2f} / {row['add_fast_mm']:.2f}",
             f"{median:.3f} / {p95:.2f} / {largest:.2f}",
             f"{row['wall_full_s']:.2f} / {row['wall_fast_s']:.2f}"]
        )  # fmt: skip
    lines += section("Agreement by object", header, rows)
    return "\n".join(lines) + "\n"
