"""The ``tacgraph`` command line, called in-process."""

from __future__ import annotations

import json

import numpy as np
from PIL import Image

from policies.cli import main


def test_render_writes_the_scene_and_both_pads_for_rest_and_each_poke(tmp_path):
    assert main(["render", "--object", "rectangle", "--seed", "1", "--out", str(tmp_path)]) == 0
    for label in ("rest", "poke1", "poke2", "poke3"):
        for kind in ("scene", "left_rgb", "right_rgb", "pads"):
            image = np.asarray(Image.open(tmp_path / f"{kind}_{label}.png"))
            assert image.ndim == 3 and image.shape[2] in (3, 4)
            assert image.std() > 5.0  # not blank
    rest = np.asarray(Image.open(tmp_path / "left_rgb_rest.png"), dtype=float)
    poke = np.asarray(Image.open(tmp_path / "left_rgb_poke1.png"), dtype=float)
    assert rest.shape == (120, 160, 3)
    assert np.abs(rest - poke).mean() > 0.5  # markers moved


def test_bench_reports_every_row_and_writes_json(tmp_path, capsys):
    path = tmp_path / "bench.json"
    argv = ["bench", "--objects", "cylinder", "--repeats", "1", "--json", str(path)]
    assert main([*argv, "--particles", "1,2"]) == 0
    result = json.loads(path.read_text())
    row = result["rows"][0]
    assert row["object"] == "cylinder"
    for key in ("reset_ms", "poke_ms", "pads_ms"):
        assert 0.0 < row[key] < 60_000.0
    assert "machine" in result and "date" in result
    rows = result["estimator"]
    assert {(row["particles"], row["steps"]) for row in rows} == {
        (k, t) for k in (1, 2) for t in (1, 3, 10, 30)
    }
    for row in rows:
        assert row["estimator"] == "tacgraph"
        assert 0 < row["update_ms_median"] <= row["update_ms_p95"]
        # K = 1 and 2 draw 3K (more where candidates tie) until the first contact, K after.
        assert 1 <= row["particles_live_mean"] <= 6 * row["particles"]
        assert 0 < row["update_ms_per_particle_median"] <= row["update_ms_p95"]
    (models,) = result["tactile_models"]  # the shipped learned models, on the cylinder
    assert models["frames"] == 4  # a grasp and the paper's three pokes
    assert 0 < models["predict_ms_median"] <= models["predict_ms_p95"]
    assert "poke ms" in capsys.readouterr().out


def test_bad_object_is_a_clear_error_not_a_traceback(tmp_path, capsys):
    assert main(["render", "--object", "teapot", "--out", str(tmp_path)]) == 2
    error = capsys.readouterr().err
    assert "teapot" in error and "cylinder" in error
    assert main(["bench", "--objects", "cylinder", "--repeats", "0"]) == 2


def test_the_main_job_compares_scripted_and_info_gain_on_the_insertion_objects():
    from policies.cli import build_parser
    from policies.evaluation.runner import EvaluationConfig

    args = build_parser().parse_args(["evaluate"])
    assert args.policies.split(",") == ["scripted", "info-gain"]
    assert args.objects == "insertion" and args.regimes == "tactile"
    # No --tactile: the evaluation's default, the learned models wherever they are present.
    assert args.tactile is None and EvaluationConfig().tactile == "learned"
