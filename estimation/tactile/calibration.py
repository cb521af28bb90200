"""``tacgraph calibrate-tactile``: the tactile models fitted to one user's sensor.

No sensor is the one the models were trained on. A user records a few dozen presses of a
known object with their own sensor (its rest image with nothing touching, then grasps, pokes
and small known motions, labelled as ``tacgraph make-tactile-data`` labels them: the depth
from the object's known geometry, the in-hand displacement from the robot's motion, the
wrench from a force/torque sensor under the fixture) in the shards' format
(:mod:`tacgraph_gym.tactile.data`; a simulated user sensor: ``make-tactile-data --sensors
one``).

The presses are split by grasp into the ones fitted on (at most ``presses``) and the ones
held out. The three models are fine-tuned from their weights on the fitted presses, the
depth model first (it sees the sensor's own rest image), then the displacement and wrench
models on the fine-tuned depth model's depths, at a fraction of the training rates, with the
targets' normalisation kept. A share of the fitted grasps (``check_fraction``) is kept aside
to check each pass: every model keeps the weights of its best pass on them, its starting
weights included, so a sensor the models already fit is not made worse by a few dozen
presses. The held-out presses are scored before and after, and the calibrated weights written
where the ``learned`` source reads them (``LearnedSourceConfig(weights=...)``).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from estimation.cache import atomic_write
from estimation.config_checks import check_fields
from estimation.tactile import WEIGHT_FILES, WEIGHTS_DIR
from estimation.tactile.inputs import depth_at_markers, marker_inputs
from estimation.tactile.models import TactileModels, load_model, save_model
from estimation.tactile.networks import MarkerNet
from estimation.tactile.training import (
    _DEPTH_LR,
    _MARKER_LR,
    _depth_batch,
    _depth_loss,
    _label_depth,
    _marker_metrics,
    _predict_depth,
    _targets,
    load_shards,
)
from estimation.validate import check_output_dir

__all__ = ["CalibrationConfig", "calibrate_tactile", "press_errors"]


@dataclass(frozen=True)
class CalibrationConfig:
    """One calibration.

    Attributes:
        presses: The most presses (samples) fitted on; the rest are held out.
        held_out_fraction: Share of the grasps held out (at least one).
        check_fraction: Share of the fitted grasps that check each pass (at least one).
        epochs: The most passes over the fitted presses, per model.
        lr_scale: The fine-tuning rate as a fraction of the training rate.
        batch_size: Presses per step.
        seed: Seeds the split and the shuffling.
    """

    presses: int = 50
    held_out_fraction: float = 0.5
    check_fraction: float = 0.25
    epochs: int = 40
    lr_scale: float = 0.3
    batch_size: int = 8
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(
            self,
            positive=("presses", "epochs", "lr_scale", "batch_size"),
            fractions=("held_out_fraction", "check_fraction"),
            non_negative=("seed",),
        )


def _marker_inputs(models: TactileModels, data: dict[str, np.ndarray], rows: np.ndarray):
    depth_mm = _predict_depth(
        models.depth, data["rgb"][rows], (data["background"], data["background_index"][rows])
    )
    grid, globals_ = marker_inputs(
        data["marker_shift_px"][rows],
        depth_at_markers(depth_mm, models.geometry),
        depth_mm.reshape(len(rows), 2, -1).max(axis=2),
        data["gap_m"][rows],
        models.geometry,
    )
    return depth_mm, torch.from_numpy(grid), torch.from_numpy(globals_)


def press_errors(
    models: TactileModels, data: dict[str, np.ndarray], rows: np.ndarray
) -> dict[str, float]:
    """The models' errors on the presses ``rows`` of ``data`` (as training scores them)."""
    with torch.inference_mode():
        depth_mm, grid, globals_ = _marker_inputs(models, data, rows)
        label = _label_depth(data["depth_mm"][rows])
        contact = label > 0.05
        errors: dict[str, float] = {
            "depth_contact_mae_mm": float(np.abs(depth_mm - label)[contact].mean())
            if contact.any()
            else 0.0
        }
        subset = {key: data[key][rows] for key in ("kind", "in_contact")}
        for kind, model in (("displacement", models.displacement), ("wrench", models.wrench)):
            prediction = model(grid, globals_).numpy()
            metrics = _marker_metrics(kind, prediction, _targets(data, kind)[rows], subset)
            errors.update({k: v for k, v in metrics.items() if not k.startswith("contact_")})
    return errors


def _grasp_split(
    groups: np.ndarray, fraction: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(rows kept, rows set aside): ``fraction`` of the grasps aside, at least one each way."""
    unique = rng.permutation(np.unique(groups))
    aside = unique[: min(max(1, int(round(fraction * len(unique)))), len(unique) - 1)]
    return np.flatnonzero(~np.isin(groups, aside)), np.flatnonzero(np.isin(groups, aside))


def _split(
    groups: np.ndarray, config: CalibrationConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(train rows, check rows, held-out rows), each of whole grasps.

    At most ``presses`` are fitted, train and check together.
    """
    rng = np.random.default_rng([config.seed, 7])
    if len(np.unique(groups)) < 3:
        raise ValueError(
            "calibration needs presses from at least three grasps (one to fit, one to check "
            "the fit, one held out for the report)"
        )
    fit, held = _grasp_split(groups, config.held_out_fraction, rng)
    if len(np.unique(groups[fit])) < 2:  # the split left one grasp to fit: hold out one
        fit, held = _grasp_split(groups, 1.0 / len(np.unique(groups)), rng)
    fit = fit[: config.presses]
    train, check = _grasp_split(groups[fit], config.check_fraction, rng)
    return fit[train], fit[check], held


def _fine_tune(
    model: nn.Module,
    steps: Any,
    check: Any,
    lr: float,
    config: CalibrationConfig,
    count: int,
    seed: int,
) -> int:
    """Up to ``config.epochs`` passes of ``steps(batch_rows) -> loss`` over ``count`` presses.

    The weights with the lowest ``check()`` loss are kept, the starting ones included.

    Returns:
        The passes the kept weights had (0: the starting weights).
    """
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    generator = torch.Generator().manual_seed(seed)

    def checked() -> float:
        model.eval()
        with torch.no_grad():
            return float(check())

    def state() -> dict[str, torch.Tensor]:
        return {key: value.detach().clone() for key, value in model.state_dict().items()}

    best_loss, best_epoch, best_state = checked(), 0, state()
    for epoch in range(1, config.epochs + 1):
        model.train()
        for batch in torch.randperm(count, generator=generator).split(config.batch_size):
            loss = steps(batch)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        check_loss = checked()
        if check_loss < best_loss:
            best_loss, best_epoch, best_state = check_loss, epoch, state()
    model.load_state_dict(best_state)
    model.eval()
    return best_epoch


def calibrate_tactile(
    presses: Path,
    out: Path,
    weights: Path | None = None,
    config: CalibrationConfig = CalibrationConfig(),
) -> dict[str, Any]:
    """Fine-tunes the models in ``weights`` (default: the shipped ones) to ``presses``.

    Args:
        presses: A folder of presses' shards, all from the user's sensor.
        out: Where the calibrated ``depth.pt``, ``displacement.pt``, ``wrench.pt`` and
            ``calibration.json`` go; not the weights' own folder.
        weights: The models to start from.
        config: The calibration.

    Returns:
        The report written to ``out/calibration.json``: the presses fitted and held out, and
        the held-out errors before and after.

    Raises:
        ValueError: If ``out`` is the weights' folder, the presses come from more than one
            sensor, or they hold fewer than two grasps.
        FileNotFoundError: If ``presses`` holds no shards.
    """
    weights = Path(WEIGHTS_DIR if weights is None else weights).resolve()
    out = check_output_dir("--out", out)
    if out.resolve() == weights:
        raise ValueError(f"--out {out} is the weights' own folder; write the calibration elsewhere")
    data = load_shards(Path(presses))
    if len(data["background"]) != 1:
        raise ValueError(
            f"the presses in {presses} come from {len(data['background'])} sensors (rest "
            "images); calibrate one sensor at a time"
        )
    fit, check, held = _split(data["group"], config)
    models = TactileModels.load(weights)
    before = press_errors(models, data, held)
    seed = int(np.random.default_rng([config.seed, 8]).integers(2**62))
    torch.manual_seed(seed)

    background = (data["background"], data["background_index"])
    fit_t, check_t = torch.from_numpy(fit), torch.from_numpy(check)

    def depth_step(batch: torch.Tensor) -> torch.Tensor:
        x, y = _depth_batch(data["rgb"], data["depth_mm"], background, fit_t[batch])
        return _depth_loss(models.depth(x), y)

    def depth_check() -> torch.Tensor:
        x, y = _depth_batch(data["rgb"], data["depth_mm"], background, check_t)
        return _depth_loss(models.depth(x), y)

    depth_lr = config.lr_scale * _DEPTH_LR
    passes = {
        "depth": _fine_tune(models.depth, depth_step, depth_check, depth_lr, config, len(fit), seed)
    }
    rows = np.concatenate([fit, check])
    _, grid, globals_ = _marker_inputs(models, data, rows)
    train, checking = torch.arange(len(fit)), torch.arange(len(fit), len(rows))
    for kind, model in (("displacement", models.displacement), ("wrench", models.wrench)):
        target = torch.from_numpy(_targets(data, kind)[rows])
        normal = (target - model.target_mean) / model.target_std

        def marker_loss(
            batch: torch.Tensor, model: MarkerNet = model, normal: torch.Tensor = normal
        ) -> torch.Tensor:
            return nn.functional.mse_loss(
                model.normalised(grid[batch], globals_[batch]), normal[batch]
            )

        def marker_step(batch: torch.Tensor, loss: Any = marker_loss) -> torch.Tensor:
            return loss(train[batch])

        def marker_check(loss: Any = marker_loss) -> torch.Tensor:
            return loss(checking)

        marker_lr = config.lr_scale * _MARKER_LR
        passes[kind] = _fine_tune(
            model, marker_step, marker_check, marker_lr, config, len(fit), seed + 1
        )
    after = press_errors(models, data, held)

    out.mkdir(parents=True, exist_ok=True)
    tuned: dict[str, nn.Module] = {
        "depth": models.depth,
        "displacement": models.displacement,
        "wrench": models.wrench,
    }
    for kind, network in tuned.items():
        _, _, meta = load_model(weights / WEIGHT_FILES[kind], kind)
        meta = {**meta, "calibrated_from": str(weights), "calibration_presses": str(presses)}
        save_model(out / WEIGHT_FILES[kind], kind, network, models.geometry, meta)
    report = {
        "weights": str(weights),
        "presses": str(presses),
        "fitted": int(len(fit) + len(check)),
        "checked": int(len(check)),
        "held_out": int(len(held)),
        "passes_kept": passes,
        "config": asdict(config),
        "before": before,
        "after": after,
    }
    atomic_write(
        out / "calibration.json", lambda handle: handle.write(json.dumps(report, indent=1)), False
    )
    return report
