"""``tacgraph eval-tactile``: the tactile models' evaluation writes every metric."""

from __future__ import annotations

import json

import numpy as np

from policies.cli import main


def test_eval_tactile_command_writes_every_metric(tmp_path):
    path = tmp_path / "eval.json"
    argv = ["eval-tactile", "--objects", "screwdriver", "--grasps", "1", "--json", str(path)]
    assert main([*argv, "--quiet"]) == 0
    result = json.loads(path.read_text())
    row = result["objects"]["screwdriver"]
    for key in (
        "depth_contact_mae_mm",
        "points_mae_mm",
        "translation_mae_mm",
        "rotation_mae_deg",
        "force_mae_n",
        "torque_mae_nmm",
        "contact_precision",
        "contact_recall",
        "contact_f1",
        "inference_ms_median",
    ):
        assert np.isfinite(row[key]) and row[key] >= 0, key
    assert set(result["goals"]) >= {"depth_contact_mae_mm", "contact_f1"}
