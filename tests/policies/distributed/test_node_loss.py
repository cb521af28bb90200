"""A node lost mid-sweep: its grasps run again on the node that is left, none lost or repeated.

Two Ray nodes on this machine (``ray.cluster_utils.Cluster``: a head and a worker node, one
CPU each), two grasps in flight, so one runs on each; the worker node is removed once the
first grasp has finished.
"""

from __future__ import annotations

import json
import threading
import time

import pytest

from policies.distributed.tasks import Backend
from policies.evaluation.config import EvaluationConfig
from policies.evaluation.journal import Journal
from policies.evaluation.runner import run_evaluation

CONFIG = EvaluationConfig(
    objects=("cylinder",), tactile="oracle", policies=("scripted",), budgets=(1,), episodes=4,
    seed=20, workers=1,
)  # fmt: skip


def _episodes(result) -> list:
    return [episode.figures() for episode in result.episodes]


def test_a_lost_nodes_grasps_run_again_elsewhere(tmp_path):
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    reference = _episodes(run_evaluation(CONFIG, progress=False))
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    worker = cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    ray.init(address=cluster.address, include_dashboard=False, log_to_driver=False)
    try:
        journal = Journal(tmp_path / "run.partial.jsonl", CONFIG, resume=False)
        outcome = {}

        def sweep():
            backend = Backend("ray", workers=2)
            outcome["result"] = run_evaluation(
                CONFIG, progress=False, journal=journal, backend=backend
            )

        thread = threading.Thread(target=sweep)
        thread.start()
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and thread.is_alive():
            if len(journal.path.read_text().splitlines()) >= 2:  # a grasp has finished
                break
            time.sleep(0.05)
        assert thread.is_alive(), "the sweep ended before a node could be removed"
        cluster.remove_node(worker)
        thread.join(300)
        journal.close()
        assert _episodes(outcome["result"]) == reference
        tasks = [json.loads(line)["task"] for line in journal.path.read_text().splitlines()[1:]]
        assert len(tasks) == len(set(tasks)) == 4
    finally:
        ray.shutdown()
        cluster.shutdown()
