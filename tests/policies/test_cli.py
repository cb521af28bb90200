"""The ``tacgraph`` command line, called in-process."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from PIL import Image

import tacgraph_gym
from estimation.tactile.calibration import CalibrationConfig
from estimation.tactile.training import TactileTrainConfig
from policies.bench import BenchConfig
from policies.cli import CONFIG_OF, build_parser, main
from policies.distributed.scaling import ScalingConfig
from policies.evaluation.config import EvaluationConfig
from policies.evaluation.markers import MarkerEvalConfig
from policies.evaluation.robustness import RobustnessConfig
from policies.evaluation.tactile import TactileEvalConfig
from policies.soak import SoakConfig
from policies.train import TrainConfig
from tacgraph_gym.tactile.data import TactileDataConfig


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
    path, page = tmp_path / "bench.json", tmp_path / "bench.md"
    argv = ["bench", "--objects", "cylinder", "--repeats", "1", "--json", str(path)]
    argv += ["--policies", "info-gain,scripted"]
    assert main([*argv, "--particles", "1,2", "--markdown", str(page)]) == 0
    result = json.loads(path.read_text())
    row = result["rows"][0]
    assert row["object"] == "cylinder"
    for key in ("reset_ms", "poke_ms", "pads_ms"):
        assert 0.0 < row[key] < 60_000.0
    stamp = result["stamp"]
    assert set(stamp) == {"command", "version", "commit", "date", "machine"}
    assert stamp["command"].startswith("tacgraph bench --objects cylinder")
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
    assert 0 < models["tracked_ms_median"] <= models["tracked_ms_p95"]  # tracking included
    assert 0 < models["latency_ms_median"]  # the last image's tracking and the models
    out = capsys.readouterr().out
    assert "poke ms" in out and "| cylinder " in out
    markdown = page.read_text()
    assert markdown.startswith("## TacGraph-Gym benchmark") and stamp["machine"] in markdown
    assert "### Estimator update by particles K and step T" in markdown
    # Each named policy's choice is timed; only info-gain scores particles.
    policies = {row["policy"]: row for row in result["policy"]}
    assert set(policies) == {"info-gain", "scripted"}
    assert policies["info-gain"]["scored_particles_mean"] > 0
    assert policies["scripted"]["scored_particles_mean"] is None
    assert policies["scripted"]["pokes_mean"] == 3.0
    assert "### Choosing a poke" in markdown and "| scripted " in markdown
    (env_row,) = result["env"]  # the env as tacgraph train makes it: three steps an episode
    assert env_row["steps"] == 3 and env_row["steps_per_s"] > 0
    assert "### The env in its training configuration" in markdown


def test_bad_object_is_a_clear_error_not_a_traceback(tmp_path, capsys):
    assert main(["render", "--object", "teapot", "--out", str(tmp_path)]) == 2
    error = capsys.readouterr().err
    assert "teapot" in error and "cylinder" in error
    assert main(["bench", "--objects", "cylinder", "--repeats", "0"]) == 2
    assert main(["bench", "--objects", "cylinder", "--policies", "teapot"]) == 2
    assert "teapot" in capsys.readouterr().err


def test_the_main_job_compares_scripted_and_info_gain_on_the_insertion_objects():
    args = build_parser().parse_args(["evaluate"])
    assert args.policies.split(",") == ["scripted", "info-gain"]
    assert args.objects == "cylinder,rectangle,quarter_cylinder,wrench"
    assert args.regimes == "tactile" and args.workers == 2
    # The learned models, wherever they are present (they ship).
    assert args.tactile == EvaluationConfig().tactile == "learned"


#: Each subcommand's required flags, and the config its defaults must give.
DEFAULTS = {
    "bench": ([], BenchConfig),
    "evaluate": ([], EvaluationConfig),
    "headline": (["--check", "README.md"], EvaluationConfig),
    "train": ([], TrainConfig),
    "make-tactile-data": (["--out", "data"], TactileDataConfig),
    "train-tactile": (["--data", "data", "--out", "weights"], TactileTrainConfig),
    "eval-tactile": ([], TactileEvalConfig),
    "soak": ([], SoakConfig),
    "scaling": ([], ScalingConfig),
    "robustness": ([], RobustnessConfig),
    "track-markers": ([], MarkerEvalConfig),
    "calibrate-tactile": (["--presses", "p", "--out", "o"], CalibrationConfig),
}


@pytest.mark.parametrize("command", sorted(DEFAULTS))
def test_every_flag_default_is_its_config_default(command):
    flags, config_class = DEFAULTS[command]
    args = build_parser().parse_args([command, *flags])
    assert CONFIG_OF[command](args) == config_class()


def test_every_subcommand_is_covered_and_its_help_shows_the_defaults(capsys):
    parser = build_parser()
    commands = parser._subparsers._group_actions[0].choices  # argparse keeps them here
    assert set(commands) == {*DEFAULTS, "render", "report", "replay", "agreement"}
    # report's and agreement's flags are all outputs, off by default
    for name in set(commands) - {"report", "agreement"}:
        with pytest.raises(SystemExit):
            parser.parse_args([name, "--help"])
        assert "(default:" in capsys.readouterr().out, name
    with pytest.raises(SystemExit):
        parser.parse_args(["evaluate", "--help"])
    assert "(default: 10)" in capsys.readouterr().out  # --episodes


def test_version_prints_the_package_version(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out == f"tacgraph {tacgraph_gym.__version__}\n"


@pytest.mark.parametrize(
    "argv",
    [
        ["render", "--object", "wrench", "--out", "{file}"],
        ["make-tactile-data", "--objects", "wrench", "--samples", "4", "--out", "{file}"],
        ["train-tactile", "--data", "{data}", "--out", "{file}"],
        ["train", "--algo", "ppo", "--timesteps", "8", "--out", "{file}"],
        ["evaluate", "--objects", "wrench", "--episodes", "1", "--json", "{folder}"],
        ["eval-tactile", "--objects", "wrench", "--json", "{folder}"],
        ["bench", "--objects", "wrench", "--markdown", "{folder}"],
        ["render", "--object", "wrench", "--seed", "-1", "--out", "{folder}"],
    ],
)
def test_bad_outputs_and_seeds_fail_before_any_work(tmp_path, capsys, argv):
    """An existing file as a folder, a folder as a file, a bad seed: exit 2, a clear line."""
    file, folder = tmp_path / "taken", tmp_path / "folder"
    file.write_text("keep me")
    folder.mkdir()
    args = [a.format(file=file, folder=folder, data=folder) for a in argv]
    started = time.monotonic()
    assert main(args) == 2
    error = capsys.readouterr().err
    assert error.startswith(f"tacgraph {argv[0]}: error:") and "Traceback" not in error
    assert "is a file" in error or "is a folder" in error or "seed" in error, error
    assert file.read_text() == "keep me" and time.monotonic() - started < 60
