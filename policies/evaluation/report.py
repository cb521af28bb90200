"""The evaluation's Markdown: the paper's Tables I-IV beside its figures, and the headline.

:func:`evaluation_markdown` gives every table of a run (``tacgraph evaluate``);
:func:`headline_markdown` gives Tables I and IV alone, for the README's headline block
(``tacgraph headline``). Each cell is ours, mean (std) over episodes, then the paper's
real-robot figure in brackets (— where the paper has none).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

from policies.evaluation.active_touch import active_touch_markdown, wanted
from policies.evaluation.config import object_label
from policies.evaluation.results import EpisodeResult, EvaluationResult, insertions
from policies.markdown import mean_std, section
from tacgraph_gym.sim.objects import INSERTION_OBJECTS, OBJECT_NAMES
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES

__all__ = ["PAPER_NAMES", "evaluation_markdown", "headline_markdown", "paper_results"]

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
_REGIME_TITLES = {"tactile": "Tactile", "vision+tactile": "Vision + Tactile"}
_REFERENCE_NOTE = (
    "Each cell: ours, mean (std) over episodes, then [the paper's real-robot figure] for "
    "reference (— where the paper has none). The paper used learned tactile models on a "
    "real robot; these runs are simulated."
)


@cache
def paper_results() -> dict[str, Any]:
    """The paper's real-robot figures (``policies/data/paper_results.json``)."""
    text = resources.files("policies").joinpath("data/paper_results.json").read_text("utf-8")
    return json.loads(text)


def evaluation_markdown(result: EvaluationResult) -> str:
    """Every table of a run, stamped.

    The paper's Tables I-IV, the t = 0 vs final ADD table and the estimators' update times.
    """
    parts = [
        "## TacGraph-Gym evaluation",
        "",
        result.stamp.markdown() + ".",
        "",
        f"{_run_summary(result)}; {len(result.episodes)} episodes in {result.wall_s:.1f} s.",
        *_sources(result),
        "",
        _REFERENCE_NOTE,
    ]
    tables = _Tables(result)
    if tables.protocol_note:
        parts += ["", tables.protocol_note]
    parts += tables.pose()
    parts += tables.contact()
    parts += tables.force()
    parts += tables.insertion()
    parts += tables.add_t0_vs_final()
    parts += tables.update_time()
    if wanted(result):
        parts += active_touch_markdown(result)
    return "\n".join(parts) + "\n"


def headline_markdown(result: EvaluationResult) -> str:
    """Tables I (final ADD) and IV (insertion) of a run, under a stamp line, for the README.

    The first line is the stamp (:meth:`policies.stamp.Stamp.markdown`); everything after it
    depends only on the figures.
    """
    tables = _Tables(result, level=4)
    parts = [
        result.stamp.markdown() + ".",
        "",
        f"{_run_summary(result)}. {_REFERENCE_NOTE}",
        *tables.pose(),
        *tables.insertion(),
    ]
    return "\n".join(parts) + "\n"


def _sources(result: EvaluationResult) -> list[str]:
    """For a merged result, one bullet per run merged: its command, commit, date, machine."""
    if not result.sources:
        return []
    runs = f"{len(result.sources)} runs" if len(result.sources) > 1 else "one run"
    lines = ["", f"Read from {runs} (the time above is the runs', summed):"]
    for stamp in result.sources:
        lines.append(
            f"- `{stamp.command}` · commit {stamp.commit} · {stamp.date} · {stamp.machine}"
        )
    return lines


def _run_summary(result: EvaluationResult) -> str:
    """What ran, in words: episodes, seeds, tactile source (and its noise), policies."""
    config = result.config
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
    return (
        f"{config.episodes} episode(s) per object and regime, grasp seeds {config.seed}–"
        f"{config.seed + config.episodes - 1}; tactile source `{config.tactile}`{noise}; "
        f"policies {', '.join(config.policies)}"
    )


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

    def __init__(self, result: EvaluationResult, level: int = 3):
        self.config = result.config
        # The paper's tables show its protocol (3 pokes, 3 mm) where it was run.
        budget, clearance = result.config.protocol
        self.episodes = tuple(
            episode
            for episode in result.episodes
            if episode.budget == budget and episode.clearance_mm == clearance
        )
        several = len(result.config.budgets) > 1 or len(result.config.clearances_mm) > 1
        self.protocol_note = (
            f"Tables I-IV show the episodes at a budget of {budget} pokes and {clearance:g} mm "
            "clearance; the active-touch section at the end shows every budget and clearance."
            if several
            else ""
        )
        self.labels = [object_label(spec) for spec in self.config.objects]
        self.level = level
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

    def _paper(self, row: _Row, *keys: str) -> Any:
        """The paper's figure for this row, or None (non-paper policies, objects, methods)."""
        if row.policy != "scripted":
            return None
        node = self.paper
        for key in keys:
            if not isinstance(node, dict) or key not in node:
                return None
            node = node[key]
        return node

    def _section(
        self, title: str, header: list[str], rows: list[list[str]], note: str = ""
    ) -> list[str]:
        return section(title, header, rows, note=note, level=self.level)

    def _cell(self, values: list[float], paper: list[float] | None) -> str:
        reference = f"{paper[0]:.2f} ({paper[1]:.2f})" if paper else "—"
        return f"{mean_std(values)} [{reference}]"

    # --- the tables
    def pose(self) -> list[str]:
        """Table I: the final ADD per object."""
        header = ["Regime", "Method", *self.labels]
        lines = []
        for row in self.rows:
            cells = []
            for label in self.labels:
                values = [episode.final_add_mm for episode in self._select(row, label)]
                paper = self._paper(row, "pose_add_mm", row.regime, row.paper_name, label)
                cells.append(self._cell(values, paper))
            lines.append([*self._lead(row), *cells])
        return self._section(
            "Table I — Pose estimation: ADD of the final estimate (mm)", header, lines
        )

    def contact(self) -> list[str]:
        """Table II: the contact point error per object and overall."""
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
        return self._section(
            "Table II — Contact point estimation: error (mm)", header, lines, note=note
        )

    def force(self) -> list[str]:
        """Table III: the contact force error per regime."""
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
        return self._section(
            "Table III — Contact force estimation: error (N)", header, lines, note=note
        )

    def insertion(self) -> list[str]:
        """Table IV: the insertions that succeeded, and the pokes per episode."""
        title = "Table IV — Peg insertion: success / attempts"
        labels = [
            object_label(spec)
            for spec in self.config.objects
            if spec in INSERTION_OBJECTS or spec not in OBJECT_NAMES
        ]
        if not labels:
            return ["", f"{'#' * self.level} {title}", "", "(no insertion object evaluated)"]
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
                k, attempts = insertions(episodes)
                paper = None
                if row.regime == "tactile":  # the paper inserted in the tactile regime only
                    key = "overall" if label is None else label
                    paper = self._paper(row, "insertion_success_tactile", row.paper_name, key)
                fraction = f"{paper[0]} / {paper[1]}" if paper else "—"
                cells.append(f"{k} / {attempts} [{fraction}]")
            lines.append(["Overall" if label is None else label, *cells])
        pokes = []
        for row in self.rows:
            episodes = [episode for episode in self._select(row) if episode.object in labels]
            counts = [len(episode.pokes) for episode in episodes]
            made = str(len(PAPER_POKES)) if row.policy == "scripted" else "—"
            pokes.append(f"{mean_std(counts)} [{made}]")
        lines.append(["Pokes per episode", *pokes])
        note = (
            "Open loop from the final rest-pose estimate. The paper inserted in the tactile "
            "regime only; its Overall is over its four objects. Pokes per episode: mean (std) "
            "over the same episodes (the paper made three)."
        )
        return self._section(title, header, lines, note=note)

    def add_t0_vs_final(self) -> list[str]:
        """The ADD at t = 0 against the final ADD, per object."""
        header = ["Regime", "Method", *self.labels]
        lines = []
        for row in self.rows:
            cells = []
            for label in self.labels:
                episodes = self._select(row, label)
                first = [episode.steps[0].add_mm for episode in episodes]
                final = [episode.final_add_mm for episode in episodes]
                cells.append(f"{mean_std(first)} → {mean_std(final)}")
            lines.append([*self._lead(row), *cells])
        note = (
            "Local geometry alone (t = 0, before any poke) against the estimate after the "
            "pokes: what contact resolves that the tactile point cloud cannot."
        )
        return self._section("ADD at t = 0 vs final (mm)", header, lines, note=note)

    def update_time(self) -> list[str]:
        """The estimators' reset and update times."""
        header = ["Regime", "Method", "Reset (ms)", "Update (ms)", "Episodes"]
        lines = []
        for row in self.rows:
            episodes = self._select(row)
            reset = [step.update_ms for episode in episodes for step in episode.steps[:1]]
            update = [step.update_ms for episode in episodes for step in episode.steps[1:]]
            times = [mean_std(reset), mean_std(update), str(len(episodes))]
            lines.append([*self._lead(row), *times])
        note = (
            "Wall time of the estimator's reset (t = 0: initial particles, ICP, set-up) and of "
            "each later update, mean (std) over every step of every object (the paper reports "
            "no timings). Each estimator runs with its own particle settings."
        )
        return self._section("Update time per estimator (ms)", header, lines, note=note)


def _step_values(episodes: list[EpisodeResult], name: str) -> list[float]:
    return [
        getattr(step, name)
        for episode in episodes
        for step in episode.steps
        if getattr(step, name) is not None
    ]
