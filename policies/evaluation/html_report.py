"""The evaluation as one self-contained HTML page (``tacgraph evaluate --html``, ``report --html``).

One file that opens with no network: the run's provenance (command, version, commit, date,
machine, the full config), the tables of :func:`~policies.evaluation.report.evaluation_markdown`
rendered by the ``markdown`` package, figures drawn by matplotlib and inlined as PNG data
(the error of the estimate after every poke, the particles' weights and costs over the steps,
the estimators' update times, success against budget and clearance where several were run),
and, where the run pictured them, a card per pictured episode: the scene with the estimate over
the truth and both pads before the insertion, the pokes the policy chose, the outcome.

A short inline script marks the page: ``data-ready`` on ``<body>`` once every image has
loaded, with the counts of images loaded and broken, and ``data-error`` with the message of any
script error (a test opens the page in headless Chromium and reads both).
"""

from __future__ import annotations

import base64
import dataclasses
import html
import io
import json
from collections import defaultdict
from collections.abc import Sequence

import numpy as np

from policies.evaluation.active_touch import draw_active_touch, wanted
from policies.evaluation.results import EpisodeResult, EvaluationResult, _jsonable
from tacgraph_gym.sim.poke_catalogue import CANONICAL_POKES, PAPER_POKES
from tacgraph_gym.sim.pokes import Poke

__all__ = ["evaluation_html"]

_STYLE = """
body { font: 15px/1.45 system-ui, sans-serif; margin: 2em auto; max-width: 1180px;
       padding: 0 1em; color: #1d1d1f; }
h1 { font-size: 1.6em; } h2 { margin-top: 2em; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: left; }
th { background: #f3f3f3; }
figure { margin: 1em 0; } figure img { max-width: 100%; }
figcaption { color: #555; font-size: 0.9em; }
.cards { display: grid; grid-template-columns: repeat(auto-fill, minmax(330px, 1fr));
         gap: 12px; }
.card { border: 1px solid #ccc; border-radius: 6px; padding: 8px; }
.card img { width: 100%; image-rendering: auto; }
.ok { color: #2b7a0b; font-weight: 600; } .fail { color: #b3261e; font-weight: 600; }
pre { background: #f6f6f6; padding: 0.8em; overflow-x: auto; font-size: 0.8em; }
.stamp { color: #444; }
"""

_SCRIPT = """
window.addEventListener("error", function (event) {
  document.body.dataset.error = String(event.message || event);
});
window.addEventListener("load", function () {
  var images = Array.prototype.slice.call(document.images);
  var loaded = images.filter(function (i) { return i.complete && i.naturalWidth > 0; });
  document.body.dataset.images = images.length;
  document.body.dataset.loaded = loaded.length;
  document.body.dataset.ready = "1";
});
"""

#: Poke names, for the cards: the discrete env's seven, then the paper's three.
_POKE_NAMES = {named.poke: named.name for named in CANONICAL_POKES} | {
    poke: f"paper poke {index}" for index, poke in enumerate(PAPER_POKES, start=1)
}


def evaluation_html(result: EvaluationResult) -> str:
    """The page for ``result`` (see the module docstring), as text."""
    import markdown

    from policies.evaluation.report import evaluation_markdown

    stamp = result.stamp
    tables = markdown.markdown(evaluation_markdown(result), extensions=["tables"])
    config_json = json.dumps(_jsonable(dataclasses.asdict(result.config)), indent=1)
    sources = "".join(
        f"<li><code>{_e(s.command)}</code> · commit {_e(s.commit)} · {_e(s.date)} · "
        f"{_e(s.machine)}</li>"
        for s in result.sources
    )
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>TacGraph-Gym evaluation · {_e(stamp.date)}</title>",
        f"<style>{_STYLE}</style><script>{_SCRIPT}</script></head><body>",
        "<h1>TacGraph-Gym evaluation</h1>",
        '<p class="stamp">'
        f"<code>{_e(stamp.command)}</code><br>tacgraph-gym {_e(stamp.version)} · commit "
        f"{_e(stamp.commit)} · {_e(stamp.date)} · {_e(stamp.machine)} · "
        f"{len(result.episodes)} episodes, {result.wall_s:.1f} s</p>",
        f"<p>Merged from:</p><ul>{sources}</ul>" if sources else "",
        f"<details><summary>The full config</summary><pre>{_e(config_json)}</pre></details>",
        "<h2>Figures</h2>",
        *_figures(result),
        *_cards(result.episodes),
        "<h2>Tables</h2>",
        tables,
        "</body></html>",
    ]
    return "\n".join(part for part in parts if part) + "\n"


def _e(text: object) -> str:
    return html.escape(str(text))


def _png(figure) -> str:
    """A matplotlib figure as an ``<img>`` with its PNG inlined."""
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100)
    data = base64.b64encode(buffer.getvalue()).decode("ascii")
    return f'<img alt="figure" src="data:image/png;base64,{data}">'


def _figure(figure, caption: str) -> str:
    return f"<figure>{_png(figure)}<figcaption>{_e(caption)}</figcaption></figure>"


def _methods(episodes: Sequence[EpisodeResult]) -> dict[str, list[EpisodeResult]]:
    """Episodes by ``estimator · policy`` (at the run's protocol budget and clearance)."""
    groups: dict[str, list[EpisodeResult]] = defaultdict(list)
    for episode in episodes:
        groups[f"{episode.estimator} · {episode.policy}"].append(episode)
    return dict(groups)


def _figures(result: EvaluationResult) -> list[str]:
    budget, clearance = result.config.protocol
    protocol = [e for e in result.episodes if e.budget == budget and e.clearance_mm == clearance]
    methods = _methods(protocol)
    where = f"budget {budget}, clearance {clearance:g} mm, every object and regime"
    parts = [
        _figure(_error_per_poke(methods), f"The estimate's ADD after each step ({where})."),
        _figure(
            _particles(methods),
            "The particles over the steps: the effective number of particles 1 / Σ w² (how "
            "many share the weight) and the best particle's cost H, mean over episodes "
            f"({where}). Estimators without particles are left out.",
        ),
        _figure(_update_times(methods), f"Update times by estimator and policy ({where})."),
    ]
    if wanted(result):
        parts.append(
            _figure(
                draw_active_touch(result),
                "Insertion success and final ADD against the poke budget, per clearance.",
            )
        )
    return parts


def _new_figure(columns: int = 1, width: float = 6.4, steps: bool = True):
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    figure = Figure(figsize=(width, 3.4), constrained_layout=True)
    axes = figure.subplots(1, columns, squeeze=False)[0]
    for axis in axes if steps else ():
        axis.xaxis.set_major_locator(MaxNLocator(integer=True))  # steps are whole
    return figure, axes


def _error_per_poke(methods: dict[str, list[EpisodeResult]]):
    figure, (axis,) = _new_figure()
    for name, episodes in methods.items():
        steps = max(len(e.steps) for e in episodes)
        means = [
            np.mean([e.steps[t].add_mm for e in episodes if len(e.steps) > t]) for t in range(steps)
        ]
        axis.plot(range(steps), means, marker="o", label=f"{name} ({len(episodes)})")
    axis.set_yscale("log")
    axis.set_xlabel("step t (0: the grasp, then one per poke)")
    axis.set_ylabel("mean ADD (mm)")
    axis.grid(alpha=0.3, which="both")
    axis.legend(fontsize=8)
    return figure


def _particles(methods: dict[str, list[EpisodeResult]]):
    figure, (left, right) = _new_figure(2, width=9.6)
    for name, episodes in methods.items():
        steps = max(len(e.steps) for e in episodes)
        effective, best = [], []
        for t in range(steps):
            here = [
                e.steps[t] for e in episodes if len(e.steps) > t and e.steps[t].particle_weights
            ]
            if not here:
                break
            effective.append(np.mean([1.0 / np.sum(np.square(s.particle_weights)) for s in here]))
            best.append(np.mean([min(s.particle_costs) for s in here]))
        if effective:
            left.plot(range(len(effective)), effective, marker="o", label=name)
            right.plot(range(len(best)), best, marker="o", label=name)
    left.set_ylabel("effective particles")
    right.set_ylabel("best particle's cost H")
    for axis in (left, right):
        axis.set_xlabel("step t")
        axis.grid(alpha=0.3)
    if left.get_legend_handles_labels()[0]:
        left.legend(fontsize=8)
    return figure


def _update_times(methods: dict[str, list[EpisodeResult]]):
    figure, (axis,) = _new_figure(width=max(6.4, 1.6 * len(methods) + 2), steps=False)
    names = list(methods)
    resets = [[e.steps[0].update_ms for e in methods[n]] for n in names]
    updates = [[s.update_ms for e in methods[n] for s in e.steps[1:]] or [np.nan] for n in names]
    positions = np.arange(len(names))
    axis.boxplot(resets, positions=positions - 0.18, widths=0.3, patch_artist=True,
                 boxprops={"facecolor": "#bcd"})  # fmt: skip
    axis.boxplot(updates, positions=positions + 0.18, widths=0.3, patch_artist=True,
                 boxprops={"facecolor": "#dcb"})  # fmt: skip
    axis.set_xticks(positions, names, fontsize=8)
    axis.set_yscale("log")
    axis.set_ylabel("ms (blue: reset at t = 0, brown: each update)")
    axis.grid(alpha=0.3, axis="y", which="both")
    return figure


def _poke_name(poke: Poke) -> str:
    """A named poke's name; any other's tilt, azimuth and aim point."""
    if poke in _POKE_NAMES:
        return _POKE_NAMES[poke]
    x_m, y_m = poke.target_xy_m
    return (
        f"tilt {np.degrees(poke.tilt_rad):.0f}° azimuth {np.degrees(poke.azimuth_rad):.0f}° "
        f"at ({1e3 * x_m:.0f}, {1e3 * y_m:.0f}) mm"
    )


def _cards(episodes: Sequence[EpisodeResult]) -> list[str]:
    pictured = [e for e in episodes if e.thumbnail_png]
    if not pictured:
        return []
    cards = []
    for e in pictured:
        pokes = ", ".join(_e(_poke_name(poke)) for poke in e.pokes) or "none"
        if e.inserted is None:
            outcome = "insertion not known (replayed)"
        elif e.inserted:
            outcome = '<span class="ok">inserted</span>'
        else:
            outcome = '<span class="fail">missed</span>'
        cards.append(
            '<div class="card">'
            f'<img alt="episode" src="data:image/png;base64,{e.thumbnail_png}">'
            f"<div><b>{_e(e.object)}</b> · {_e(e.estimator)} · {_e(e.policy)} · seed {e.seed} · "
            f"budget {e.budget} · {e.clearance_mm:g} mm</div>"
            f"<div>pokes: {pokes}</div>"
            f"<div>{outcome}, final ADD {e.final_add_mm:.2f} mm, peak force "
            f"{e.insertion_max_force_n:.1f} N</div></div>"
        )
    return [
        "<h2>Episodes</h2>",
        "<p>The pictured episodes before their insertion: the scene with the truth in "
        "green and the estimate in yellow-olive (contacts: true red, estimated purple), and "
        "the left pad above the right.</p>",
        f'<div class="cards">{"".join(cards)}</div>',
    ]
