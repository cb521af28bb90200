"""``tacgraph evaluate --backend ray``: the results of ``--workers 1``, a killed worker's task
retried, a killed driver's sweep resumed, with nothing lost or repeated."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from policies.cli import main
from policies.distributed.tasks import Backend
from policies.evaluation.config import EvaluationConfig
from policies.evaluation.journal import Journal, journal_path
from policies.evaluation.results import EpisodeResult
from policies.evaluation.runner import run_evaluation

#: Four grasps (two policies × two seeds), one poke each, oracle inputs: a small sweep.
FLAGS = ["--objects", "cylinder", "--tactile", "oracle", "--policies", "scripted,random"]
FLAGS += ["--budgets", "1", "--episodes", "2", "--seed", "3"]
CONFIG = EvaluationConfig(
    objects=("cylinder",), tactile="oracle", policies=("scripted", "random"), budgets=(1,),
    episodes=2, seed=3, workers=1,
)  # fmt: skip


def _episodes(result) -> list:
    """The episodes without their timings, from a result or a results file's JSON."""
    if isinstance(result, dict):
        return [EpisodeResult.from_json(episode).figures() for episode in result["episodes"]]
    return [episode.figures() for episode in result.episodes]


@pytest.fixture(scope="module")
def reference():
    """The sweep in this process, one grasp after another."""
    return _episodes(run_evaluation(CONFIG, progress=False))


def test_ray_gives_the_results_of_one_worker_for_any_workers_and_order(ray_instance, reference):
    one = run_evaluation(CONFIG, progress=False, backend=Backend("ray", workers=1))
    assert _episodes(one) == reference
    reordered = Backend("ray", workers=2, order_seed=5)
    assert _episodes(run_evaluation(CONFIG, progress=False, backend=reordered)) == reference


def _task_workers() -> list[int]:
    """PIDs of Ray workers running a task now (Ray titles them after the task's function)."""
    pids = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and (entry / "cmdline").read_bytes().startswith(b"ray::_call"):
                pids.append(int(entry.name))
        except OSError:
            continue
    return pids


def test_a_killed_workers_task_is_retried_and_nothing_is_lost(ray_instance, reference, tmp_path):
    journal = Journal(tmp_path / "run.partial.jsonl", CONFIG, resume=False)
    outcome = {}

    def sweep():
        backend = Backend("ray", workers=2)
        outcome["result"] = run_evaluation(CONFIG, progress=False, journal=journal, backend=backend)

    thread = threading.Thread(target=sweep)
    thread.start()
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and thread.is_alive() and time.monotonic() < deadline:
        running = _task_workers()
        if running:
            os.kill(running[0], signal.SIGKILL)
            killed = running[0]
        time.sleep(0.05)
    thread.join(300)
    journal.close()
    assert killed is not None, "no Ray worker was seen running a task"
    assert _episodes(outcome["result"]) == reference
    lines = (tmp_path / "run.partial.jsonl").read_text().splitlines()
    tasks = [json.loads(line)["task"] for line in lines[1:]]
    assert len(tasks) == len(set(tasks)) == 4  # every grasp once: none lost, none repeated


def test_a_killed_drivers_sweep_resumes_without_loss_or_repeats(ray_instance, reference, tmp_path):
    out = tmp_path / "sweep.json"
    journal = journal_path(out)
    address = ray_instance.get_runtime_context().gcs_address
    argv = ["evaluate", *FLAGS, "--backend", "ray", "--address", address, "--workers", "1"]
    argv += ["--json", str(out)]
    code = f"import sys; from policies.cli import main; sys.exit(main({argv!r}))"
    driver = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and driver.poll() is None:
            if journal.exists() and len(journal.read_text().splitlines()) >= 2:
                break  # the header and at least one finished grasp
            time.sleep(0.05)
        assert driver.poll() is None, "the driver finished before it could be killed"
        driver.send_signal(signal.SIGKILL)
        driver.wait(30)
    finally:
        driver.kill()
    kept = [json.loads(line)["task"] for line in journal.read_text().splitlines()[1:]]
    assert 1 <= len(kept) < 4 and not out.exists()
    assert main([*argv, "--resume"]) == 0
    assert _episodes(json.loads(out.read_text())) == reference
    assert not journal.exists()  # the outputs are written: the journal is gone
