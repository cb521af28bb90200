"""``tacgraph evaluate``: the paper's protocol end to end, parallel determinism, tables, errors."""

from __future__ import annotations

import json

import pytest

from policies.cli import main
from policies.evaluation.runner import (
    EpisodeResult,
    EvaluationConfig,
    EvaluationResult,
    StepResult,
    episode_rngs,
    paper_results,
    run_evaluation,
)
from tacgraph_gym.sim.objects import INSERTION_OBJECTS, OBJECT_NAMES
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.tactile.source import default_tactile_source

TIMING = ("update_ms", "wall_s")


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """``tacgraph evaluate`` on the wrench, two episodes, one worker; JSON and Markdown."""
    folder = tmp_path_factory.mktemp("evaluate")
    json_path, markdown_path = folder / "eval.json", folder / "eval.md"
    argv = ["evaluate", "--objects", "wrench", "--episodes", "2", "--seed", "4"]
    argv += ["--policies", "scripted", "--workers", "1"]
    argv += ["--json", str(json_path), "--markdown", str(markdown_path)]
    assert main(argv) == 0
    yield json.loads(json_path.read_text()), markdown_path.read_text()


def _without_timing(value):
    if isinstance(value, dict):
        return {key: _without_timing(item) for key, item in value.items() if key not in TIMING}
    if isinstance(value, list):
        return [_without_timing(item) for item in value]
    return value


def test_json_has_every_field_with_the_right_types(cli_run):
    result, _ = cli_run
    assert set(result) == {"config", "summary", "episodes"}
    assert result["config"]["objects"] == ["wrench"] and result["config"]["episodes"] == 2
    assert [episode["seed"] for episode in result["episodes"]] == [4, 5]
    for episode in result["episodes"]:
        assert episode["object"] == "wrench" and episode["estimator"] == "tacgraph"
        assert (episode["regime"], episode["tactile"], episode["policy"]) == (
            "tactile",
            default_tactile_source(),
            "scripted",
        )
        assert isinstance(episode["inserted"], bool)
        assert isinstance(episode["final_add_mm"], float) and episode["final_add_mm"] >= 0.0
        assert isinstance(episode["wall_s"], float) and episode["wall_s"] > 0.0
        assert len(episode["pokes"]) == len(PAPER_POKES)
        assert episode["pokes"][0]["target_xy_m"] == list(PAPER_POKES[0].target_xy_m)
        steps = episode["steps"]
        assert [step["t"] for step in steps] == [0, 1, 2, 3]
        assert episode["final_add_mm"] == steps[-1]["add_mm"]
        for step in steps:
            assert isinstance(step["add_mm"], float) and step["add_mm"] >= 0.0
            assert isinstance(step["update_ms"], float) and step["update_ms"] > 0.0
            assert isinstance(step["trusted"], bool)
            for name in ("contact_err_mm", "force_err_n"):
                assert step[name] is None or (isinstance(step[name], float) and step[name] >= 0)
        # The rest grasp has no contact, so nothing to score; the paper's pokes all touch.
        assert steps[0]["contact_err_mm"] is None and steps[0]["force_err_n"] is None
        assert not steps[0]["in_contact"] and not steps[0]["detected_contact"]
        assert all(step["in_contact"] for step in steps[1:])


def test_parallel_workers_give_the_same_results(cli_run):
    serial, _ = cli_run
    config = EvaluationConfig(objects=("wrench",), episodes=2, seed=4, workers=2)
    parallel = run_evaluation(config, progress=False).to_json()
    assert _without_timing(parallel["episodes"]) == _without_timing(serial["episodes"])


def test_markdown_has_the_papers_four_tables_and_its_figures(cli_run):
    _, markdown = cli_run
    for header in ("Table I", "Table II", "Table III", "Table IV", "ADD at t = 0 vs final"):
        assert f"### {header}" in markdown
    paper = paper_results()
    add_mean, add_std = paper["pose_add_mm"]["tactile"]["TacGraph"]["wrench"]
    assert f"[{add_mean:.2f} ({add_std:.2f})]" in markdown  # 0.78 (0.40)
    k, n = paper["insertion_success_tactile"]["TacGraph"]["wrench"]
    assert f"[{k} / {n}]" in markdown


def test_tables_aggregate_as_hand_computed(tmp_path):
    """Two hand-made episodes per object, one of them a custom mesh the paper never saw."""
    peg = tmp_path / "peg.stl"
    peg.write_text("solid peg\nendsolid peg\n")  # only its name is read here
    config = EvaluationConfig(objects=("cylinder", str(peg)), episodes=2)

    def episode(name: str, adds: tuple[float, float], inserted: bool) -> EpisodeResult:
        common = dict(update_ms=1.0, trusted=True)
        steps = (
            StepResult(t=0, add_mm=adds[0], contact_err_mm=None, force_err_n=None,
                       in_contact=False, detected_contact=False, **common),
            StepResult(t=1, add_mm=adds[1], contact_err_mm=2.0 if inserted else 4.0,
                       force_err_n=0.5, in_contact=True, detected_contact=True, **common),
        )  # fmt: skip
        return EpisodeResult(
            object=name,
            estimator="tacgraph",
            regime="tactile",
            tactile="oracle",
            policy="scripted",
            seed=0,
            steps=steps,
            final_add_mm=adds[1],
            inserted=inserted,
            pokes=(PAPER_POKES[0],),
            insertion_max_force_n=0.0,
            insertion_depth_m=0.02,
            wall_s=1.0,
        )

    episodes = (
        episode("cylinder", (9.0, 1.0), True),
        episode("cylinder", (11.0, 3.0), False),
        episode("peg", (5.0, 2.0), True),
        episode("peg", (5.0, 2.0), True),
    )
    markdown = EvaluationResult(config, episodes, 1.0).markdown()
    assert "| cylinder " in markdown and "| peg " in markdown
    assert "2.00 (1.00) [2.96 (2.54)]" in markdown  # ADD: ours, then the paper's
    assert "2.00 (0.00) [—]" in markdown  # no paper figure for a custom mesh
    assert "10.00 (1.00) → 2.00 (1.00)" in markdown  # ADD at t = 0 vs final
    assert "3.00 (1.00) [3.29 (1.52)]" in markdown  # contact: cylinder
    assert "2.50 (0.87) [3.72 (3.78)]" in markdown  # contact: overall, pooled over steps
    assert "0.50 (0.00) [0.61 (0.36)]" in markdown  # force
    assert "1 / 2 [7 / 10]" in markdown and "3 / 4 [23 / 40]" in markdown  # insertion
    assert "| Pokes per episode | 1.00 (0.00) [3]" in markdown  # one poke each; the paper's 3
    summary = EvaluationResult(config, episodes, 1.0).summary()
    assert [(row["object"], row["inserted"], row["pokes_mean"]) for row in summary] == [
        ("cylinder", 1, 1.0),
        ("peg", 2, 1.0),
    ]
    assert summary[0]["final_add_mm_mean"] == pytest.approx(2.0)


def test_active_and_random_policies_run_and_repeat_across_workers(tmp_path):
    """``--policies info-gain,random`` on one object and one episode: rows in every table,
    the pokes in the JSON, the same results from two workers."""
    json_path = tmp_path / "eval.json"
    argv = ["evaluate", "--objects", "rectangle", "--episodes", "1", "--seed", "2"]
    assert main([*argv, "--policies", "info-gain,random", "--json", str(json_path)]) == 0
    result = json.loads(json_path.read_text())
    episodes = {episode["policy"]: episode for episode in result["episodes"]}
    assert set(episodes) == {"info-gain", "random"}
    assert len(episodes["random"]["pokes"]) == 3
    assert 0 <= len(episodes["info-gain"]["pokes"]) <= 3
    for episode in episodes.values():
        assert len(episode["steps"]) == len(episode["pokes"]) + 1
    assert {row["policy"]: row["pokes_mean"] for row in result["summary"]} == {
        policy: float(len(episode["pokes"])) for policy, episode in episodes.items()
    }
    config = EvaluationConfig(
        objects=("rectangle",), policies=("info-gain", "random"), episodes=1, seed=2, workers=2
    )
    parallel = run_evaluation(config, progress=False)
    assert _without_timing(parallel.to_json()["episodes"]) == _without_timing(result["episodes"])
    markdown = parallel.markdown()
    for method in ("TacGraph · info-gain", "TacGraph · random"):
        assert markdown.count(f"| {method} ") >= 4  # Tables I-III and ADD at t = 0 vs final
        assert f"{method} (Tactile)" in markdown  # Table IV
    assert "| Pokes per episode " in markdown


def test_objects_expand_and_are_named():
    assert EvaluationConfig(objects=("all",)).objects == OBJECT_NAMES
    assert EvaluationConfig().objects == INSERTION_OBJECTS
    with pytest.raises(ValueError, match="listed twice"):
        EvaluationConfig(objects=("insertion", "wrench"))


def test_tactile_noise_is_shared_across_estimators_but_not_episodes():
    sensor, estimator = episode_rngs(3, "wrench", "tacgraph", "tactile", "oracle", "scripted")
    sensor_icp, estimator_icp = episode_rngs(3, "wrench", "icp", "tactile", "oracle", "scripted")
    sensor_next, _ = episode_rngs(4, "wrench", "tacgraph", "tactile", "oracle", "scripted")
    draws = [rng.random() for rng in (sensor, estimator, sensor_icp, estimator_icp, sensor_next)]
    assert draws[0] == draws[2]  # the same observations for every estimator
    assert len(set(draws[:2] + draws[3:])) == 4


@pytest.mark.parametrize(
    "flags, words",
    [
        (["--objects", "teapot"], ["teapot", "cylinder", "insertion"]),
        (["--estimators", "oracle-pose"], ["oracle-pose", "tacgraph"]),
        (["--regimes", "vision"], ["vision", "tactile", "vision+tactile"]),
        (["--tactile", "learned-v9"], ["learned-v9", "oracle"]),
        (["--policies", "ppo-v9"], ["ppo-v9", "scripted"]),
        (["--episodes", "0"], ["episodes", "at least 1"]),
        (["--workers", "0"], ["workers", "at least 1"]),
        (["--seed", "-1"], ["seed", "at least 0"]),
        (["--episodes", "two"], ["--episodes", "invalid int"]),
    ],
)
def test_bad_flags_exit_2_with_a_useful_message(flags, words, capsys):
    assert main(["evaluate", *flags]) == 2
    error = capsys.readouterr().err
    for word in words:
        assert word in error
