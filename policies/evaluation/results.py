"""The evaluation's results: steps, episodes, the whole run, and their JSON form."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from policies.evaluation.config import EvaluationConfig
from policies.stamp import Stamp
from tacgraph_gym.envs.scoring import EpisodeStep
from tacgraph_gym.sim.pokes import Poke

__all__ = ["RESULTS_FORMAT", "EpisodeResult", "EvaluationResult", "StepResult", "insertions"]

#: The ``"format"`` of a results file (``tacgraph evaluate --json``, ``tacgraph report --json``).
RESULTS_FORMAT = "tacgraph-evaluation/1"


@dataclass(frozen=True)
class StepResult:
    """One estimator update, scored against the truth.

    Attributes:
        t: Step: 0 at the rest grasp, then one per poke.
        add_mm: ADD of the estimated object pose o_t, mm, over
            :data:`~tacgraph_gym.envs.episode.ADD_POINTS` surface points.
        contact_err_mm: Contact point error, mm; None where the truth or the estimate has
            no contact.
        force_err_n: Contact force error, N; None likewise.
        update_ms: Wall time of the estimator's reset (t = 0) or update, ms.
        trusted: The estimator's own ``Estimate.trusted``.
        in_contact: The simulator had a contact at this step.
        detected_contact: The tactile source reported contact (b_t).
        particle_weights: The estimate's particles' normalised weights, in its order (empty
            for an estimator without particles, and in files written before they were kept).
        particle_costs: Their costs H (lower is better), likewise.
    """

    t: int
    add_mm: float
    contact_err_mm: float | None
    force_err_n: float | None
    update_ms: float
    trusted: bool
    in_contact: bool
    detected_contact: bool
    particle_weights: tuple[float, ...] = ()
    particle_costs: tuple[float, ...] = ()

    @classmethod
    def of(cls, step: EpisodeStep) -> StepResult:
        """The result of one episode step."""
        return cls(
            t=step.frame.t,
            add_mm=step.errors.add_mm,
            contact_err_mm=step.errors.contact_error_mm,
            force_err_n=step.errors.force_error_n,
            update_ms=step.update_ms,
            trusted=bool(step.estimate.trusted),
            in_contact=step.frame.in_contact,
            detected_contact=bool(step.observation.in_contact),
            particle_weights=tuple(float(p.weight) for p in step.estimate.particles),
            particle_costs=tuple(float(p.cost) for p in step.estimate.particles),
        )


@dataclass(frozen=True)
class EpisodeResult:
    """One episode.

    Attributes:
        object: The object's name (a mesh file's stem).
        estimator: The estimator's name.
        regime: The sensing regime.
        tactile: The tactile source's name.
        policy: The policy's name.
        seed: The grasp seed.
        budget: The most pokes the policy was allowed.
        clearance_mm: The fixture's total clearance, mm.
        steps: One per estimator update (reset, then each poke).
        final_add_mm: ADD at the last step, mm.
        inserted: The open-loop insertion from the final rest-pose estimate succeeded; None
            where it is not known (``tacgraph replay`` of another estimator: no simulator
            to insert with).
        pokes: The pokes made, in order (angles rad, lengths m, world frame).
        insertion_max_force_n: Largest force the fixture felt, N.
        insertion_depth_m: How deep the true tip went below the fixture's top, m.
        wall_s: Wall time of the whole episode, s.
        thumbnail_png: The last step before the insertion pictured, base64 PNG
            (:func:`policies.evaluation.runner.episode_thumbnail`), where one was asked for.
    """

    object: str
    estimator: str
    regime: str
    tactile: str
    policy: str
    seed: int
    budget: int
    clearance_mm: float
    steps: tuple[StepResult, ...]
    final_add_mm: float
    inserted: bool | None
    pokes: tuple[Poke, ...]
    insertion_max_force_n: float
    insertion_depth_m: float
    wall_s: float
    thumbnail_png: str | None = None

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (pokes as dicts, tuples as lists)."""
        return _jsonable(dataclasses.asdict(self))

    def figures(self) -> dict[str, Any]:
        """:meth:`to_json` without what may differ between two runs of the same episode.

        The wall times (``wall_s``, each step's ``update_ms``) and the picture
        (``thumbnail_png``) go; two runs of one episode on any backend or machine of the same
        install give the same figures (what ``tacgraph report`` and the tests compare).
        """
        data = self.to_json()
        for name in ("wall_s", "thumbnail_png"):
            data.pop(name)
        for step in data["steps"]:
            step.pop("update_ms")
        return data

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> EpisodeResult:
        """The episode that :meth:`to_json` wrote (plain data only: nothing is executed).

        Raises:
            ValueError: For a dict that is not one of :meth:`to_json`'s.
        """
        try:
            fields = dict(data)
            fields["steps"] = tuple(
                StepResult(
                    **{
                        **step,
                        "particle_weights": tuple(step.get("particle_weights", ())),
                        "particle_costs": tuple(step.get("particle_costs", ())),
                    }
                )
                for step in fields["steps"]
            )
            fields["pokes"] = tuple(
                Poke(**{**poke, "target_xy_m": tuple(poke["target_xy_m"])})
                for poke in fields["pokes"]
            )
            return cls(**fields)
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"not an episode result: {error}") from error


@dataclass(frozen=True)
class EvaluationResult:
    """Every episode of a run, in a fixed order.

    The order is objects, regimes, clearances, budgets, estimators, policies, episodes, each
    in the config's order.

    Attributes:
        config: What was run.
        episodes: The episodes.
        wall_s: Wall time of the whole run, s.
        stamp: What ran it, where and when.
        sources: For a merged result (``tacgraph report``), the stamps of the runs merged.
    """

    config: EvaluationConfig
    episodes: tuple[EpisodeResult, ...]
    wall_s: float
    stamp: Stamp
    sources: tuple[Stamp, ...] = ()

    def to_json(self) -> dict[str, Any]:
        """The result as JSON-ready data, for ``json.dump``.

        ``{"format", "stamp", "config", "wall_s", "summary", "episodes"}``, and ``"sources"``
        for a merged result.
        """
        data = {
            "format": RESULTS_FORMAT,
            "stamp": self.stamp.to_json(),
            "config": _jsonable(dataclasses.asdict(self.config)),
            "wall_s": self.wall_s,
            "summary": self.summary(),
            "episodes": [episode.to_json() for episode in self.episodes],
        }
        if self.sources:
            data["sources"] = [source.to_json() for source in self.sources]
        return data

    @classmethod
    def from_json(cls, data: Any) -> EvaluationResult:
        """The result that :meth:`to_json` wrote (plain data only: nothing is executed).

        Files written before ``"format"`` and ``"wall_s"`` were recorded are read too.

        Raises:
            ValueError: For data that is not such a result, naming what is wrong.
        """
        if not isinstance(data, dict) or data.get("format", RESULTS_FORMAT) != RESULTS_FORMAT:
            raise ValueError(f"not a {RESULTS_FORMAT} results file")
        try:
            config = EvaluationConfig.from_json(data["config"])
            stamp = Stamp(**data["stamp"])
            sources = tuple(Stamp(**source) for source in data.get("sources", ()))
            episodes = tuple(EpisodeResult.from_json(episode) for episode in data["episodes"])
            wall_s = float(data.get("wall_s", sum(episode.wall_s for episode in episodes)))
        except (KeyError, TypeError) as error:
            raise ValueError(f"not a results file: {error}") from error
        return cls(config, episodes, wall_s, stamp, sources)

    def summary(self) -> list[dict[str, Any]]:
        """Per object, regime, clearance, budget, estimator and policy: the aggregates.

        In the episodes' order. Each row has the episode count, the mean final ADD (mm), the
        insertions that succeeded and the mean number of pokes.
        """
        groups: dict[tuple, list[EpisodeResult]] = {}
        for episode in self.episodes:
            key = (
                episode.object,
                episode.regime,
                episode.clearance_mm,
                episode.budget,
                episode.estimator,
                episode.policy,
            )
            groups.setdefault(key, []).append(episode)
        return [
            {
                "object": key[0],
                "regime": key[1],
                "clearance_mm": key[2],
                "budget": key[3],
                "estimator": key[4],
                "policy": key[5],
                "episodes": len(episodes),
                "final_add_mm_mean": float(np.mean([e.final_add_mm for e in episodes])),
                "inserted": insertions(episodes)[0],
                "insertions_known": insertions(episodes)[1],
                "pokes_mean": float(np.mean([len(e.pokes) for e in episodes])),
            }
            for key, episodes in groups.items()
        ]


def insertions(episodes: Iterable[EpisodeResult]) -> tuple[int, int]:
    """(successes, attempts) over the episodes whose insertion is known."""
    known = [episode.inserted for episode in episodes if episode.inserted is not None]
    return sum(known), len(known)


def _jsonable(value: Any) -> Any:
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
