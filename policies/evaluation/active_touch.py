"""Does the choice of poke matter? Insertion and final ADD against poke budget and clearance.

Every policy is shown beside two references run on the same grasps: ``random`` pokes (the
floor) and ``hindsight`` (the ceiling, :mod:`policies.evaluation.hindsight`), and, where run,
``best-fixed``, the best order of the paper's pokes (:mod:`policies.evaluation.best_fixed`).
The share of
the floor-to-ceiling gap that a policy closes is

    gap closed = (policy's successes − random's) / (hindsight's − random's)

over the same grasps, undefined (—) where the ceiling does not rise above the floor. Beside it
stands a 95 % interval from a paired bootstrap: the grasps resampled with replacement, each
resample scoring all three policies on the same grasps (the evaluation gives every policy of
a grasp the same noise, so the grasps are the unit that varies). With 80 grasps the interval
of a share is tens of points wide: it says which differences one run can resolve.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from policies.evaluation.config import BEST_FIXED, HINDSIGHT
from policies.evaluation.results import EpisodeResult, EvaluationResult, insertions
from policies.markdown import section

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = [
    "RANDOM",
    "active_touch_figure",
    "active_touch_markdown",
    "draw_active_touch",
    "gap_closed",
    "gap_interval",
    "wanted",
]

#: The floor's policy name.
RANDOM = "random"
#: Resamples of the grasps behind a gap's interval.
BOOTSTRAP_RESAMPLES = 2000


def wanted(result: EvaluationResult) -> bool:
    """Whether a run measured what this section reports.

    Several budgets or clearances, or the hindsight reference.
    """
    config = result.config
    return len(config.budgets) > 1 or len(config.clearances_mm) > 1 or HINDSIGHT in config.policies


def _cell(result: EvaluationResult, policy: str, budget: int, clearance_mm: float,
          objects: Iterable[str] | None = None) -> list[EpisodeResult]:  # fmt: skip
    chosen = None if objects is None else set(objects)
    return [
        episode
        for episode in result.episodes
        if episode.policy == policy
        and episode.budget == budget
        and episode.clearance_mm == clearance_mm
        and (chosen is None or episode.object in chosen)
    ]


def gap_closed(policy: int, floor: int, ceiling: int) -> float | None:
    """The share of the floor-to-ceiling gap a policy's success count closes, or None.

    Args:
        policy: The policy's successes.
        floor: The random policy's, on the same grasps.
        ceiling: The hindsight policy's, on the same grasps.
    """
    return None if ceiling <= floor else (policy - floor) / (ceiling - floor)


def gap_interval(
    policy: np.ndarray,
    floor: np.ndarray,
    ceiling: np.ndarray,
    rng: np.random.Generator,
    resamples: int = BOOTSTRAP_RESAMPLES,
) -> tuple[float, float] | None:
    """The 95 % paired-bootstrap interval of :func:`gap_closed`, or None.

    Args:
        policy: (G,) whether the policy inserted on each grasp.
        floor: (G,) the random policy's outcomes on the same grasps, in the same order.
        ceiling: (G,) the hindsight policy's, likewise.
        rng: Draws the resampled grasps.
        resamples: How many resamples of the G grasps.

    Returns:
        The 2.5th and 97.5th percentiles of the share over the resamples where the ceiling
        rises above the floor; None if fewer than half of them do, or G is 0.

    Raises:
        ValueError: For arrays of different lengths.
    """
    outcomes = np.stack([np.asarray(a, float) for a in (policy, floor, ceiling)])
    count = outcomes.shape[1]
    if count == 0:
        return None
    picks = rng.integers(count, size=(resamples, count))
    successes = outcomes[:, picks].sum(axis=2)  # (3, resamples)
    rises = successes[2] > successes[1]
    if rises.mean() < 0.5:
        return None
    shares = (successes[0] - successes[1])[rises] / (successes[2] - successes[1])[rises]
    low, high = np.percentile(shares, [2.5, 97.5])
    return float(low), float(high)


def _paired_outcomes(
    result: EvaluationResult, policies: Iterable[str], budget: int, clearance_mm: float
) -> list[np.ndarray]:
    """Each policy's (G,) insertion outcomes on the grasps (object, seed) they all played."""
    by_policy = [
        {(e.object, e.seed): bool(e.inserted) for e in _cell(result, name, budget, clearance_mm)}
        for name in policies
    ]
    grasps = sorted(set.intersection(*(set(outcomes) for outcomes in by_policy)))
    return [np.array([outcomes[g] for g in grasps], bool) for outcomes in by_policy]


def active_touch_markdown(result: EvaluationResult, level: int = 3) -> list[str]:
    """The section's tables, as Markdown lines: success and ADD, gap closed, per object."""
    config = result.config
    labels = list(dict.fromkeys(episode.object for episode in result.episodes))
    lines = ["", f"{'#' * level} Active touch: insertion against poke budget and clearance", ""]
    references = {
        RANDOM: "uniformly random pokes (the floor)",
        HINDSIGHT: "the candidate poke that turns out best, chosen with the truth (exhaustive "
        "at budget 1, greedy beyond; the ceiling)",
        BEST_FIXED: "the order of the paper's pokes that inserts most often on these grasps, "
        "per object",
    }
    described = "; ".join(
        f"`{name}`: {text}" for name, text in references.items() if name in config.policies
    )
    lines.append(
        "Each cell: insertions that succeeded / episodes, then the mean final ADD (mm), over "
        f"{', '.join(labels)} on the same grasps (seeds {config.seed}–"
        f"{config.seed + config.episodes - 1}). "
        + (f"{described}. " if described else "")
        + "A budget is the most pokes a policy may make; the pokes column is the mean it made."
    )
    header = ["Policy"] + [f"{b} poke{'s' * (b != 1)}" for b in config.budgets] + ["pokes"]
    for clearance in config.clearances_mm:
        rows = []
        for policy in config.policies:
            cells, pokes = [], []
            for budget in config.budgets:
                episodes = _cell(result, policy, budget, clearance)
                inserted, attempts = insertions(episodes)
                add = np.mean([episode.final_add_mm for episode in episodes])
                cells.append(f"{inserted} / {attempts} · {add:.2f}")
                pokes.append(np.mean([len(episode.pokes) for episode in episodes]))
            rows.append([policy, *cells, " / ".join(f"{p:.2f}" for p in pokes)])
        lines += section(f"Clearance {clearance:g} mm", header, rows, level=level + 1)
    lines += _gap_table(result, level)
    lines += _object_table(result, level)
    return lines


def _gap_table(result: EvaluationResult, level: int) -> list[str]:
    config = result.config
    if RANDOM not in config.policies or HINDSIGHT not in config.policies:
        return [
            "",
            "(Run `random` and `hindsight` among the policies for the share of the gap each "
            "policy closes.)",
        ]
    columns = [(c, b) for c in config.clearances_mm for b in config.budgets]
    header = ["Policy"] + [f"{c:g} mm, {b} poke{'s' * (b != 1)}" for c, b in columns]
    rows = []
    for policy in config.policies:
        if policy in (RANDOM, HINDSIGHT):
            continue
        cells = []
        for clearance, budget in columns:
            mine, floor, ceiling = _paired_outcomes(
                result, (policy, RANDOM, HINDSIGHT), budget, clearance
            )
            share = gap_closed(int(mine.sum()), int(floor.sum()), int(ceiling.sum()))
            interval = gap_interval(mine, floor, ceiling, np.random.default_rng(0))
            text = "—" if share is None else f"{100 * share:.0f} %"
            if share is not None and interval is not None:
                text += f" ({100 * interval[0]:.0f} to {100 * interval[1]:.0f})"
            cells.append(text)
        rows.append([policy, *cells])
    note = (
        "(policy − random) / (hindsight − random) in successes on the same grasps; — where "
        "hindsight does no better than random. In brackets, the 95 % interval of a paired "
        f"bootstrap over the grasps ({BOOTSTRAP_RESAMPLES:,} resamples)."
    )
    return section("Share of the random-to-hindsight gap closed", header, rows, note, level + 1)


def _object_table(result: EvaluationResult, level: int) -> list[str]:
    config = result.config
    labels = list(dict.fromkeys(episode.object for episode in result.episodes))
    header = ["Object", "Clearance", "Budget", *config.policies]
    rows = []
    for label in labels:
        for clearance in config.clearances_mm:
            for budget in config.budgets:
                cells = []
                for policy in config.policies:
                    episodes = _cell(result, policy, budget, clearance, [label])
                    cells.append("{} / {}".format(*insertions(episodes)))
                rows.append([label, f"{clearance:g} mm", str(budget), *cells])
    return section("Insertions per object", header, rows, level=level + 1)


def active_touch_figure(result: EvaluationResult, path: str | Path) -> Path:
    """A PNG of :func:`draw_active_touch`.

    Returns:
        The path written.
    """
    target = Path(path)
    draw_active_touch(result).savefig(target, dpi=110)
    return target


def draw_active_touch(result: EvaluationResult) -> Figure:
    """Success rate and final ADD against the poke budget.

    Success rate on top, mean final ADD below, a panel per clearance, a line per policy (the
    references dashed).
    """
    from matplotlib.figure import Figure
    from matplotlib.ticker import LogLocator, ScalarFormatter

    config = result.config
    budgets = list(config.budgets)
    columns = len(config.clearances_mm)
    figure = Figure(figsize=(3.6 * columns + 1.2, 5.6), constrained_layout=True)
    axes = figure.subplots(2, columns, sharex=True, squeeze=False)
    styles = {
        RANDOM: ("0.45", "--", "s"),
        HINDSIGHT: ("black", "--", "^"),
        BEST_FIXED: ("0.3", ":", "D"),
    }
    palette = iter(f"C{i}" for i in range(10))
    colors = {policy: styles.get(policy, (next(palette), "-", "o")) for policy in config.policies}
    episodes_per_point = 0
    for column, clearance in enumerate(config.clearances_mm):
        top, bottom = axes[0, column], axes[1, column]
        for policy in config.policies:
            color, line, marker = colors[policy]
            rates, adds = [], []
            for budget in budgets:
                episodes = _cell(result, policy, budget, clearance)
                episodes_per_point = max(episodes_per_point, len(episodes))
                done, attempts = insertions(episodes)
                rates.append(done / attempts if attempts else np.nan)
                adds.append(np.mean([e.final_add_mm for e in episodes]))
            top.plot(budgets, rates, line, color=color, marker=marker, label=policy)
            bottom.plot(budgets, adds, line, color=color, marker=marker, label=policy)
        top.set_title(f"clearance {clearance:g} mm")
        top.set_ylim(min(0.5, top.get_ylim()[0]), 1.02)
        top.grid(alpha=0.3)
        bottom.set_yscale("log")  # a few lost grasps would flatten everything else
        bottom.yaxis.set_major_formatter(ScalarFormatter())
        # Labels at 1, 2 and 5 of each decade only: every minor tick labelled crowds near 1.
        bottom.yaxis.set_minor_locator(LogLocator(base=10.0, subs=(2.0, 5.0)))
        bottom.yaxis.set_minor_formatter(ScalarFormatter())
        bottom.grid(alpha=0.3, which="both")
        bottom.set_xlabel("poke budget")
        bottom.set_xticks(budgets)
    axes[0, 0].set_ylabel("insertion success rate")
    axes[1, 0].set_ylabel("final ADD (mm)")
    axes[0, -1].legend(loc="lower right", fontsize=8)
    labels = ", ".join(dict.fromkeys(episode.object for episode in result.episodes))
    figure.suptitle(
        f"Active touch ({labels}), episodes per point: {episodes_per_point}; "
        f"{config.tactile} tactile inputs",
        fontsize=9,
    )
    return figure
