"""``tacgraph report``: runs split by seed or policy merge into the whole run; mismatched
runs are refused, saying how they differ."""

from __future__ import annotations

import copy
import json

import pytest

from policies.cli import main
from policies.evaluation.merge import load_result, merge_results
from policies.evaluation.results import EpisodeResult, EvaluationResult

TINY = ["--objects", "cylinder", "--tactile", "oracle", "--budgets", "1", "--workers", "1"]


def _figures(episodes: list) -> list:
    """Results-file episodes without their timings (:meth:`EpisodeResult.figures`)."""
    return [EpisodeResult.from_json(episode).figures() for episode in episodes]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The whole sweep (two policies × two seeds), and the same split three ways, as files."""
    folder = tmp_path_factory.mktemp("merge")
    parts = {
        "whole": ["--policies", "scripted,random", "--episodes", "2", "--seed", "0"],
        "seed0": ["--policies", "scripted,random", "--episodes", "1", "--seed", "0"],
        "seed1_scripted": ["--policies", "scripted", "--episodes", "1", "--seed", "1"],
        "seed1_random": ["--policies", "random", "--episodes", "1", "--seed", "1"],
    }
    for name, flags in parts.items():
        assert main(["evaluate", *TINY, *flags, "--json", str(folder / f"{name}.json")]) == 0
    return folder


def test_split_runs_merge_into_the_whole_run(runs, capsys):
    capsys.readouterr()
    parts = [runs / f"{name}.json" for name in ("seed1_scripted", "seed1_random", "seed0")]
    out = runs / "merged.json"
    assert (
        main(["report", *map(str, parts), "--json", str(out), "--markdown", str(runs / "m.md")])
        == 0
    )
    merged, whole = json.loads(out.read_text()), json.loads((runs / "whole.json").read_text())
    assert _figures(merged["episodes"]) == _figures(whole["episodes"])
    assert merged["summary"] == whole["summary"]
    assert merged["config"]["seed"] == 0 and merged["config"]["episodes"] == 2
    assert len(merged["sources"]) == 3
    printed = capsys.readouterr().out
    assert "Read from 3 runs" in printed and "Table IV" in printed
    assert (runs / "m.md").read_text() in printed + "\n"


def test_an_episode_in_two_runs_is_kept_once(runs):
    whole, part = load_result(runs / "whole.json"), load_result(runs / "seed0.json")
    merged = merge_results([("whole", whole), ("seed0", part)])
    assert [e.figures() for e in merged.episodes] == [e.figures() for e in whole.episodes]


def _edited(path, edit) -> EvaluationResult:
    data = copy.deepcopy(json.loads(path.read_text()))
    edit(data)
    return EvaluationResult.from_json(data)


def _tactile(data):
    data["config"]["tactile"] = "learned"


def _sensors(data):
    data["config"]["tactile"] = "learned"
    data["config"]["sensor_band"] = [0.0, 1.0]


def _version(data):
    data["stamp"]["version"] = "0.1.0"


def _seed(data):
    data["config"]["seed"] = 5
    for episode in data["episodes"]:
        episode["seed"] = 5


def _figure(data):
    data["episodes"][0]["final_add_mm"] += 1.0


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (_tactile, r"configurations disagree: tactile: 'oracle' in a, 'learned' in b"),
        (_sensors, r"sensor_band: None in a, \(0\.0, 1\.0\) in b"),
        (_version, r"tacgraph-gym version: 0\.2\.0 in a, 0\.1\.0 in b|version: .* in a, 0\.1\.0"),
        (_seed, r"seeds leave a gap: 1–4 are in none of them \(they cover 0, 5\)"),
        (_figure, r"a and b disagree on the episode object=cylinder.*seed=0 \(final_add_mm"),
    ],
    ids=["tactile", "sensors", "version", "seed-gap", "different-figures"],
)
def test_runs_that_disagree_are_refused_with_the_difference(runs, edit, message):
    ours = load_result(runs / "seed0.json")
    with pytest.raises(ValueError, match=message):
        merge_results([("a", ours), ("b", _edited(runs / "seed0.json", edit))])


def test_runs_that_leave_holes_in_the_grid_are_refused(runs, capsys):
    code = main(["report", str(runs / "seed0.json"), str(runs / "seed1_scripted.json")])
    assert code == 2
    error = capsys.readouterr().err
    assert "1 episodes are in none of them" in error and "policy=random, seed=1" in error


def test_report_refuses_files_that_are_not_results_and_inputs_as_outputs(runs, tmp_path, capsys):
    journal = tmp_path / "x.json.partial.jsonl"
    journal.write_text('{"format": "tacgraph-evaluation-journal/1"}\n')
    assert main(["report", str(journal)]) == 2
    assert "completes with evaluate --resume" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "none.json")]) == 2
    assert "no results file" in capsys.readouterr().err
    seed0 = str(runs / "seed0.json")
    assert main(["report", seed0, "--json", seed0]) == 2
    assert "would overwrite an input" in capsys.readouterr().err


def test_agreement_pairs_a_fast_run_with_the_full_one(runs, tmp_path, capsys):
    """The same grasps with the simulated return and without: outcomes and estimates agree."""
    full = tmp_path / "full.json"
    flags = ["--policies", "scripted,random", "--episodes", "2", "--seed", "0"]
    assert main(["evaluate", *TINY, *flags, "--simulate-return", "--json", str(full)]) == 0
    assert load_result(full).config.simulate_return
    page = tmp_path / "agreement.md"
    capsys.readouterr()
    assert main(["agreement", str(full), str(runs / "whole.json"), "--markdown", str(page)]) == 0
    text = page.read_text()
    assert "| all " in text and "Episodes paired: 4 (unpaired: 0)" in text
    row = next(line for line in text.splitlines() if line.startswith("| all "))
    assert "100.0%" in row.split("|")[3]  # the insertion outcomes agree
    with pytest.raises(ValueError, match="seed"):
        from policies.evaluation.agreement import compare_runs

        compare_runs(load_result(full), load_result(runs / "seed1_scripted.json"))
    assert main(["report", str(full), str(runs / "whole.json")]) == 2  # paths not merged
    assert "simulate_return" in capsys.readouterr().err
    # A file from before the fast path ran the simulated return.
    from policies.evaluation.config import EvaluationConfig

    old = json.loads((runs / "whole.json").read_text())["config"]
    del old["simulate_return"]
    assert EvaluationConfig.from_json(old).simulate_return
    # ... and keyed its generators by the policy: it is not merged with a newer run.
    del old["rngs_by_policy"]
    assert EvaluationConfig.from_json(old).rngs_by_policy
    older = json.loads((runs / "whole.json").read_text())
    del older["config"]["rngs_by_policy"]
    (tmp_path / "older.json").write_text(json.dumps(older))
    assert main(["report", str(tmp_path / "older.json"), str(runs / "seed1_scripted.json")]) == 2
    assert "rngs_by_policy" in capsys.readouterr().err
