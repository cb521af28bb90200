"""``tacgraph robustness``: the estimator's margin against sensor noise and variation.

One ``evaluate`` run per level, on the same grasps, and final ADD, contact error and
insertion success against the level:

- ``oracle`` source: level L multiplies every sigma of its noise
  (:class:`~tacgraph_gym.tactile.oracle.OracleNoiseConfig`; 0 is the truth itself);
- ``learned`` source: each grasp's sensor pair is drawn in the band (0, L) of
  :class:`~tacgraph_gym.tactile.sensors.SensorVariation` (L = 0: the nominal pad; 1 the
  training range; 2 twice the variation), image noise included (the variation's read and
  shot noise grow with L).

Each level's full results can be written beside (``--results-dir``), so any figure here can be
traced to its episodes and re-reported.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from estimation.cache import atomic_write
from estimation.config_checks import check_fields
from policies.evaluation.config import EvaluationConfig
from policies.markdown import section

__all__ = ["RobustnessConfig", "robustness_figure", "robustness_markdown", "run_robustness"]


@dataclass(frozen=True)
class RobustnessConfig:
    """A sweep over noise and variation levels.

    Attributes:
        base: The evaluation at every level (its ``tactile`` picks what a level means).
        levels: The levels, non-negative, in the order run.
    """

    base: EvaluationConfig = field(default_factory=EvaluationConfig)
    levels: tuple[float, ...] = (0.0, 1.0, 2.0)

    def __post_init__(self) -> None:
        check_fields(self, non_negative=("levels",))
        if not self.levels or len(set(self.levels)) != len(self.levels):
            raise ValueError(f"--levels must be distinct numbers >= 0, got {self.levels}")
        if self.base.tactile not in ("oracle", "learned"):
            raise ValueError(
                f"robustness sweeps the oracle or the learned source, not {self.base.tactile}"
            )

    def at(self, level: float) -> EvaluationConfig:
        """The evaluation at ``level`` (see the module docstring)."""
        base = self.base
        if base.tactile == "oracle":
            noise = base.oracle_noise
            scaled = {
                f.name: getattr(noise, f.name) * level
                for f in dataclasses.fields(noise)
                if "_sigma_" in f.name
            }
            return dataclasses.replace(base, oracle_noise=dataclasses.replace(noise, **scaled))
        band = None if level == 0 else (0.0, float(level))
        return dataclasses.replace(base, sensor_band=band)


def _write_text(text: str, handle: Any) -> None:
    handle.write(text)


def _summary(result: Any) -> dict[str, dict[str, float]]:
    """Per object (and ``all``): mean final ADD, mean final contact error, insertion rate."""
    by_object: dict[str, list[Any]] = {}
    for episode in result.episodes:
        by_object.setdefault(episode.object, []).append(episode)
    if len(by_object) > 1:
        by_object["all"] = list(result.episodes)
    rows = {}
    for name, episodes in by_object.items():
        contact = [e.steps[-1].contact_err_mm for e in episodes]
        contact = [c for c in contact if c is not None]
        inserted = [e.inserted for e in episodes if e.inserted is not None]
        rows[name] = {
            "episodes": len(episodes),
            "final_add_mm": float(np.mean([e.final_add_mm for e in episodes])),
            "contact_err_mm": float(np.mean(contact)) if contact else math.nan,
            "inserted": float(np.mean(inserted)) if inserted else math.nan,
        }
    return rows


def run_robustness(
    config: RobustnessConfig,
    progress: bool = True,
    command: str | None = None,
    results_dir: Path | None = None,
) -> dict[str, Any]:
    """Runs the evaluation at every level; returns per level and object the figures."""
    from policies.evaluation.runner import run_evaluation

    levels = []
    for level in config.levels:
        result = run_evaluation(config.at(level), progress=progress, command=command)
        if results_dir is not None:
            path = Path(results_dir) / f"level_{level:g}.json"
            atomic_write(path, functools.partial(_write_text, json.dumps(result.to_json())), False)
        levels.append({"level": float(level), "objects": _summary(result), "wall_s": result.wall_s})
    return {
        "tactile": config.base.tactile,
        "marker_field": config.base.marker_field,
        "policies": list(config.base.policies),
        "budgets": list(config.base.budgets),
        "episodes": config.base.episodes,
        "seed": config.base.seed,
        "levels": levels,
    }


def _meaning(tactile: str) -> str:
    if tactile == "oracle":
        return "the oracle's noise, as a multiple of its default sigmas (0: the truth)"
    return (
        "the learned source's sensors drawn per grasp in the band (0, level) of the sensor "
        "variation (0: the nominal pad; 1: the training range; 2: twice it), image noise included"
    )


def robustness_markdown(result: dict[str, Any], stamp_line: str) -> str:
    """The page: per level and object, final ADD, contact error and insertion success."""
    lines = ["## Robustness: the estimator against sensor noise and variation", ""]
    lines += [stamp_line + ".", ""]
    lines.append(
        f"Level: {_meaning(result['tactile'])}. Policies {', '.join(result['policies'])}, "
        f"budgets {', '.join(map(str, result['budgets']))}, {result['episodes']} grasps an "
        f"object from seed {result['seed']}, markers: {result['marker_field']}. Final ADD and "
        "contact error are means over the episodes, mm."
    )
    header = ["level", "object", "episodes", "final ADD mm", "contact err mm", "inserted"]
    rows = []
    for level in result["levels"]:
        for name, row in level["objects"].items():
            inserted = "—" if math.isnan(row["inserted"]) else f"{row['inserted']:.0%}"
            contact = "—" if math.isnan(row["contact_err_mm"]) else f"{row['contact_err_mm']:.2f}"
            rows.append([f"{level['level']:g}", name, str(row["episodes"]),
                         f"{row['final_add_mm']:.2f}", contact, inserted])  # fmt: skip
    lines += section("Final ADD, contact error and insertion by level", header, rows)
    return "\n".join(lines) + "\n"


def robustness_figure(result: dict[str, Any]) -> bytes:
    """Three panels against the level (final ADD, contact error, insertion), a line an object."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = [level["level"] for level in result["levels"]]
    names = list(result["levels"][0]["objects"])
    panels = [("final_add_mm", "final ADD (mm)"), ("contact_err_mm", "contact error (mm)"),
              ("inserted", "insertion success")]  # fmt: skip
    figure, axes = plt.subplots(1, 3, figsize=(12, 3.6), layout="constrained")
    for axis, (key, label) in zip(axes, panels, strict=True):
        for name in names:
            values = [level["objects"][name][key] for level in result["levels"]]
            style = {"color": "black", "linewidth": 2.5} if name == "all" else {"alpha": 0.8}
            axis.plot(levels, values, marker="o", label=name, **style)
        axis.set_xlabel("noise / variation level")
        axis.set_ylabel(label)
        axis.grid(alpha=0.3)
        if key == "inserted":
            axis.set_ylim(-0.02, 1.02)
    axes[0].legend(fontsize=8)
    figure.suptitle(f"{result['tactile']} source: {_meaning(result['tactile'])}", fontsize=9)
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110)
    plt.close(figure)
    return buffer.getvalue()
