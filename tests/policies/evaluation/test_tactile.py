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


def test_eval_tactile_on_tracked_markers_and_held_out_sensors(tmp_path):
    """The same grasps through the tracker and on drawn sensors: the config says so, and
    the errors stay those of working models (the tracked field is the renderer's to a
    fraction of a pixel)."""
    rows = {}
    for name, extra in (
        ("renderer", []),
        ("tracked", ["--marker-field", "tracked"]),
        ("held-out", ["--marker-field", "tracked", "--sensor-band", "1,1.5"]),
    ):
        path = tmp_path / f"{name}.json"
        argv = ["eval-tactile", "--objects", "wrench", "--grasps", "1", "--json", str(path)]
        assert main([*argv, *extra, "--quiet"]) == 0
        rows[name] = json.loads(path.read_text())
    assert rows["held-out"]["config"]["sensor_band"] == [1.0, 1.5]
    assert rows["tracked"]["config"]["marker_field"] == "tracked"
    renderer, tracked = rows["renderer"]["all"], rows["tracked"]["all"]
    assert tracked["depth_contact_mae_mm"] == renderer["depth_contact_mae_mm"]  # same images
    assert abs(tracked["translation_mae_mm"] - renderer["translation_mae_mm"]) < 0.1
    assert rows["held-out"]["all"]["translation_mae_mm"] < 1.0
