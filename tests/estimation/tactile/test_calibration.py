"""``tacgraph calibrate-tactile``: the shipped models fine-tuned to one simulated sensor."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from estimation.tactile import WEIGHTS_DIR
from estimation.tactile.calibration import CalibrationConfig, calibrate_tactile
from estimation.tactile.models import TactileModels
from tacgraph_gym.tactile.data import TactileDataConfig, make_tactile_data

PRESSES = TactileDataConfig(
    objects=("cylinder",),
    samples=12,
    shard_size=6,
    pokes_per_grasp=1,
    deltas_per_grasp=2,
    sensors="one",
    sensor_band=(1.0, 1.5),
    marker_field="tracked",
)


@pytest.fixture(scope="module")
def presses(tmp_path_factory):
    folder = tmp_path_factory.mktemp("presses")
    make_tactile_data(PRESSES, folder, progress=False)
    return folder


def test_one_sensor_sees_every_shard_of_a_users_presses(presses):
    backgrounds = [np.load(path)["background"] for path in sorted(presses.glob("shard_*.npz"))]
    assert len(backgrounds) == 2 and np.array_equal(backgrounds[0], backgrounds[1])


def test_calibration_fine_tunes_scores_held_out_presses_and_writes_loadable_models(
    presses, tmp_path
):
    out = tmp_path / "calibrated"
    config = CalibrationConfig(presses=8, epochs=2, held_out_fraction=0.34)
    report = calibrate_tactile(presses, out, config=config)
    assert 0 < report["checked"] < report["fitted"] <= 8 and report["held_out"] > 0
    assert set(report["passes_kept"]) == {"depth", "displacement", "wrench"}
    for errors in (report["before"], report["after"]):
        assert set(errors) >= {"depth_contact_mae_mm", "translation_mae_mm", "force_mae_n"}
        assert all(math.isfinite(value) for value in errors.values())
    if any(report["passes_kept"].values()):
        assert report["before"] != report["after"]  # the models moved
    assert json.loads((out / "calibration.json").read_text()) == report
    calibrated, shipped = TactileModels.load(out), TactileModels.load(WEIGHTS_DIR)
    assert calibrated.contact_threshold_n == shipped.contact_threshold_n
    changed = any(
        not np.array_equal(a.detach().numpy(), b.detach().numpy())
        for a, b in zip(calibrated.depth.parameters(), shipped.depth.parameters(), strict=True)
    )
    assert changed == (report["passes_kept"]["depth"] > 0)


def test_a_fit_that_never_helps_keeps_the_starting_weights():
    """Passes are kept only where the check grasps improve: a zero rate changes nothing."""
    import torch

    from estimation.tactile.calibration import _fine_tune

    model = torch.nn.Linear(3, 1)
    before = [p.detach().clone() for p in model.parameters()]
    x = torch.randn(8, 3)
    kept = _fine_tune(
        model,
        lambda batch: model(x[batch]).pow(2).mean(),
        lambda: model(x).pow(2).mean() + 1.0,
        0.0,
        CalibrationConfig(epochs=3),
        8,
        0,
    )
    assert kept == 0
    assert all(torch.equal(a, b) for a, b in zip(before, model.parameters(), strict=True))


def test_calibration_refuses_the_weights_folder_and_mixed_sensors(presses, tmp_path):
    with pytest.raises(ValueError, match="weights' own folder"):
        calibrate_tactile(presses, WEIGHTS_DIR)
    mixed = tmp_path / "mixed"
    varied = TactileDataConfig(objects=("cylinder",), samples=4, shard_size=2,
                               pokes_per_grasp=0, deltas_per_grasp=1, sensors="varied")  # fmt: skip
    make_tactile_data(varied, mixed, progress=False)
    with pytest.raises(ValueError, match="come from 2 sensors"):
        calibrate_tactile(mixed, tmp_path / "out")
    with pytest.raises(ValueError, match="held_out_fraction"):
        CalibrationConfig(held_out_fraction=1.5)
