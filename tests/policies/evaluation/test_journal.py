"""An evaluation streams its episodes to a journal; an interrupted run resumes from it."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from policies.cli import main
from policies.evaluation.config import EvaluationConfig
from policies.evaluation.journal import Journal, journal_path
from policies.evaluation.results import EpisodeResult, StepResult
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES

STEP = StepResult(t=0, add_mm=1.0, contact_err_mm=None, force_err_n=None, update_ms=3.0,
                  trusted=True, in_contact=False, detected_contact=False)  # fmt: skip
EPISODE = EpisodeResult(
    object="wrench", estimator="tacgraph", regime="tactile", tactile="oracle", policy="scripted",
    seed=0, budget=1, clearance_mm=3.0, steps=(STEP, dataclasses.replace(STEP, t=1)),
    final_add_mm=1.0, inserted=True, pokes=(PAPER_POKES[0],), insertion_max_force_n=0.5,
    insertion_depth_m=0.02, wall_s=1.0,
)  # fmt: skip
CONFIG = EvaluationConfig(objects=("wrench",), episodes=2, tactile="oracle")


def test_an_episode_round_trips_through_json():
    assert EpisodeResult.from_json(json.loads(json.dumps(EPISODE.to_json()))) == EPISODE
    with pytest.raises(ValueError, match="not an episode result"):
        EpisodeResult.from_json({"object": "wrench"})


def test_a_journal_keeps_finished_tasks_and_drops_a_cut_line(tmp_path):
    path = tmp_path / "run.partial.jsonl"
    journal = Journal(path, CONFIG, resume=False)
    journal.record("a", [EPISODE])
    journal.record("b", [EPISODE, dataclasses.replace(EPISODE, seed=1)])
    journal.close()
    with open(path, "a") as file:
        file.write('{"task": "c", "episodes": [')  # killed in the middle of a line
    resumed = Journal(path, dataclasses.replace(CONFIG, workers=1), resume=True)
    assert set(resumed.done) == {"a", "b"} and len(resumed.done["b"]) == 2
    resumed.record("c", [EPISODE])
    resumed.close()
    lines = path.read_text().splitlines()
    assert len(lines) == 4 and all(json.loads(line) for line in lines)


def test_a_journal_is_not_overwritten_or_mixed_with_another_run(tmp_path):
    path = tmp_path / "run.partial.jsonl"
    Journal(path, CONFIG, resume=False).close()
    # Stopped before its first grasp (a preflight error): nothing to keep, a new run starts.
    Journal(path, dataclasses.replace(CONFIG, episodes=5), resume=False).close()
    journal = Journal(path, CONFIG, resume=False)
    journal.record("a", [EPISODE])
    journal.close()
    with pytest.raises(FileExistsError, match="--resume"):
        Journal(path, CONFIG, resume=False)
    with pytest.raises(ValueError, match="episodes: journal 2, now 3"):
        Journal(path, dataclasses.replace(CONFIG, episodes=3), resume=True)
    path.write_text("hello\n")
    with pytest.raises(ValueError, match="not an evaluation journal"):
        Journal(path, CONFIG, resume=True)


ARGS = ["--objects", "wrench", "--policies", "scripted", "--tactile", "oracle", "--episodes",
        "3", "--seed", "40", "--workers", "1", "--budgets", "1"]  # fmt: skip


def _episodes(path):
    """The results' episodes without their timings."""
    episodes = json.loads(path.read_text())["episodes"]
    for episode in episodes:
        episode.pop("wall_s")
        for step in episode["steps"]:
            step.pop("update_ms")
    return episodes


@pytest.mark.slow
def test_a_killed_evaluation_resumes_to_the_uninterrupted_results(tmp_path):
    whole, cut = tmp_path / "whole.json", tmp_path / "cut.json"
    assert main(["evaluate", *ARGS, "--json", str(whole)]) == 0
    command = [sys.executable, "-m", "policies.cli", "evaluate", *ARGS, "--json", str(cut)]
    run = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    journal = journal_path(cut)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and run.poll() is None:
        if journal.exists() and len(journal.read_text().splitlines()) >= 2:
            break  # the header and one finished grasp
        time.sleep(0.05)
    os.kill(run.pid, signal.SIGKILL)
    run.wait()
    assert not cut.exists() and journal.exists()
    kept = len(journal.read_text().splitlines()) - 1
    assert 1 <= kept < 3
    assert main(["evaluate", *ARGS, "--json", str(cut)]) == 2  # refused: resume, or delete it
    assert main(["evaluate", *ARGS, "--json", str(cut), "--resume"]) == 0
    assert _episodes(cut) == _episodes(whole) and not journal.exists()


@pytest.mark.parametrize(
    ("make", "words"),
    [
        (lambda tmp: (tmp / "folder").mkdir() or tmp / "folder", "is a folder"),
        (lambda tmp: (tmp / "file").write_text("x") and tmp / "file" / "out.json", "cannot write"),
    ],
)
def test_outputs_are_checked_before_any_episode(tmp_path, capsys, make, words):
    target = make(tmp_path)
    started = time.monotonic()
    assert main(["evaluate", *ARGS, "--json", str(target)]) == 2
    assert words in capsys.readouterr().err and time.monotonic() - started < 30
