"""``tacgraph train-tactile``: supervised training of the three tactile models (paper V-B).

The depth model trains first, on every pad image of the training grasps. The displacement
and wrench models then train on marker inputs built with the *trained depth model's*
predictions (not the depth labels), so at training time they meet the same depth errors as
in the loop.

- **Split**: by grasp (``group``), ``val_fraction`` of them held out, so no grasp is seen by
  both sides.
- **Early stopping** on the held-out loss (``patience`` epochs), the learning rate halved
  after two epochs without progress; the best epoch's weights are what is written.
- **Logs**: ``<kind>_log.csv`` per model (one row per epoch: losses, held-out errors, time).
- **Resumable**: ``checkpoints/<kind>.pt`` after every epoch (weights, optimiser, scheduler,
  history); a rerun continues from there, and skips models already finished. Batches are
  shuffled by a ``torch.Generator`` seeded from ``numpy.random.default_rng([seed, model,
  epoch])``, so a resumed run draws what an uninterrupted one would.
- **Summary**: ``summary.json`` with each model's held-out errors, sizes and times.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import time
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from estimation.cache import atomic_write
from estimation.config_checks import check_fields
from estimation.tactile import WEIGHT_FILES
from estimation.tactile.inputs import (
    DEG_PER_RAD,
    PadGeometry,
    depth_at_markers,
    depth_inputs,
    marker_inputs,
    pool_depth,
)
from estimation.tactile.models import CONTACT_THRESHOLD_N, save_model
from estimation.tactile.networks import DepthUNet, DepthUNetConfig, MarkerNet, MarkerNetConfig
from estimation.validate import check_number, check_output_dir, check_positive_int

__all__ = ["SAMPLE_FIELDS", "TactileTrainConfig", "load_shards", "train_tactile"]

# Adam learning rates of the depth model, and of the displacement and wrench models.
_DEPTH_LR = 2e-3
_MARKER_LR = 1e-3
# A held-out loss counts as better when it is below the best by more than this fraction of
# it (tiny gains at a decayed learning rate do not).
_MIN_IMPROVEMENT = 0.003
#: Sample kinds whose contact label is a real contact (rest and poke frames, not deltas).
_REAL_CONTACT_KINDS = (0, 1)


@dataclass(frozen=True)
class TactileTrainConfig:
    """One training run of the three models.

    Attributes:
        depth_epochs: Upper bound on the depth model's epochs.
        marker_epochs: Upper bound on the displacement and wrench models' epochs (each).
        patience: Stop a model after this many epochs without a better held-out loss.
        batch_size: Samples per step (a depth step sees both pads of each).
        val_fraction: Share of the grasps held out, in (0, 1).
        seed: Seeds the split, the initial weights and the shuffling.
        threads: torch CPU threads.
        max_steps: Stop each model after this many optimiser steps (None: no limit).
        marker_weight_decay: The displacement and wrench models' decoupled weight decay
            (AdamW; Adam at 0). Their first layer holds most of their weights, which overfit
            the training samples without it.
        depth: The depth model's architecture.
        marker: The displacement and wrench models' architecture.
    """

    depth_epochs: int = 12
    marker_epochs: int = 60
    patience: int = 6
    batch_size: int = 32
    val_fraction: float = 0.15
    seed: int = 0
    threads: int = 2
    max_steps: int | None = None
    marker_weight_decay: float = 0.3
    depth: DepthUNetConfig = DepthUNetConfig()
    marker: MarkerNetConfig = MarkerNetConfig()

    def __post_init__(self) -> None:
        check_fields(self)  # every field's type (estimation.config_checks)
        for name in ("depth_epochs", "marker_epochs", "patience", "batch_size", "threads"):
            check_positive_int(f"--{name.replace('_', '-')}", getattr(self, name))
        check_number("--marker-weight-decay", self.marker_weight_decay, minimum=0.0)
        if self.max_steps is not None:
            check_positive_int("--max-steps", self.max_steps)
        if not 0.0 < check_number("--val-fraction", self.val_fraction) < 1.0:
            raise ValueError(f"--val-fraction must be in (0, 1), got {self.val_fraction}")


def _split(groups: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """(N,) bool: True for the samples of the held-out grasps (at least one grasp)."""
    unique = np.unique(groups)
    if len(unique) < 2:
        raise ValueError("the data set needs at least two grasps to hold one out")
    held = rng.permutation(unique)[: max(1, int(round(fraction * len(unique))))]
    return np.isin(groups, held)


def _geometry_from_manifest(folder: Path) -> PadGeometry:
    """The pad a data folder was made for (its ``manifest.json``)."""
    manifest = json.loads((folder / "manifest.json").read_text())
    return PadGeometry.from_plain(manifest["geometry"])


class _Run:
    """The epoch loop shared by the three models: checkpoints, logs, early stopping."""

    def __init__(
        self,
        kind: str,
        index: int,
        model: nn.Module,
        lr: float,
        config: TactileTrainConfig,
        out: Path,
        decay: float = 0.0,
    ):
        self.kind, self.index, self.model, self.config, self.out = kind, index, model, config, out
        self.max_epochs = config.depth_epochs if kind == "depth" else config.marker_epochs
        self.optimizer = (
            torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=decay)
            if decay
            else torch.optim.Adam(model.parameters(), lr=lr)
        )
        self.scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
            self.optimizer, factor=0.5, patience=1
        )
        self.checkpoint = out / "checkpoints" / f"{kind}.pt"
        self.log = out / f"{kind}_log.csv"
        self.epoch, self.steps, self.bad_epochs, self.seconds = 0, 0, 0, 0.0
        self.best_loss = math.inf
        self.best_state: dict[str, torch.Tensor] | None = None
        self.best_metrics: dict[str, float] = {}
        self.finished = False
        if self.checkpoint.is_file():
            state = torch.load(self.checkpoint, map_location="cpu", weights_only=True)
            model.load_state_dict(state["model"])
            self.optimizer.load_state_dict(state["optimizer"])
            self.scheduler.load_state_dict(state["scheduler"])
            self.best_state = state["best_state"]
            for name in ("epoch", "steps", "bad_epochs", "seconds", "best_loss", "finished"):
                setattr(self, name, state[name])
            self.best_metrics = json.loads(state["best_metrics"])
            # A rerun with a smaller epoch budget stops at once.
            self.finished = self.finished or self.epoch >= self.max_epochs

    def batches(self, count: int) -> list[torch.Tensor]:
        """This epoch's shuffled index batches (seeded by model and epoch)."""
        rng = np.random.default_rng([self.config.seed, self.index, self.epoch])
        generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
        order = torch.randperm(count, generator=generator)
        return list(order.split(self.config.batch_size))

    def end_epoch(
        self, train_loss: float, val_loss: float, metrics: dict[str, float], seconds: float
    ) -> None:
        """Books one epoch: the learning rate, the best weights, the log and the checkpoint."""
        self.epoch += 1
        self.seconds += seconds
        self.scheduler.step(val_loss)
        if val_loss < self.best_loss * (1.0 - _MIN_IMPROVEMENT):
            self.best_loss, self.bad_epochs = val_loss, 0
            self.best_state = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
            self.best_metrics = metrics
        else:
            self.bad_epochs += 1
        out_of_steps = self.config.max_steps is not None and self.steps >= self.config.max_steps
        self.finished = (
            self.bad_epochs >= self.config.patience or self.epoch >= self.max_epochs or out_of_steps
        )
        row = {
            "epoch": self.epoch,
            "steps": self.steps,
            "lr": self.optimizer.param_groups[0]["lr"],
            "train_loss": train_loss,
            "val_loss": val_loss,
            **metrics,
            "seconds": round(self.seconds, 1),
        }
        new = not self.log.exists()
        with self.log.open("a", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(row))
            if new:
                writer.writeheader()
            writer.writerow(row)
        state = {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "best_state": self.best_state,
            "best_metrics": json.dumps(self.best_metrics),
            **{
                name: getattr(self, name)
                for name in ("epoch", "steps", "bad_epochs", "seconds", "best_loss", "finished")
            },
        }
        atomic_write(self.checkpoint, lambda handle: torch.save(state, handle))

    def best_model(self) -> nn.Module:
        """The model with the best epoch's weights, in eval mode."""
        if self.best_state is not None:
            self.model.load_state_dict(self.best_state)
        self.model.eval()
        return self.model


def _depth_batch(
    rgb: np.ndarray,
    depth_mm: np.ndarray,
    background: tuple[np.ndarray, np.ndarray],
    index: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(2B, 6, h, w) inputs and (2B, h, w) mm labels of the samples ``index``."""
    idx = index.numpy()
    x = depth_inputs(rgb[idx], _background(background, idx))  # (B, 2, 6, h, w)
    y = _label_depth(depth_mm[idx])
    return torch.from_numpy(x.reshape(-1, *x.shape[2:])), torch.from_numpy(
        y.reshape(-1, *y.shape[2:])
    )


def _background(background: tuple[np.ndarray, np.ndarray], idx: np.ndarray) -> np.ndarray:
    """(B, 2, h, w, 3) the sensors' no-contact images of the samples ``idx``.

    ``background`` is ``(table, index)``: (S, 2, h, w, 3) the data's sensor pairs and (N,)
    each sample's row of it.
    """
    table, index = background
    return table[index[idx]]


def _label_depth(depth_mm: np.ndarray) -> np.ndarray:
    """The stored (..., h, w) depth labels at the depth model's (h / 2, w / 2), float32 mm."""
    return pool_depth(depth_mm, 2)


def _depth_loss(prediction: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
    """L1 over the pad plus L1 over its contact pixels (mm): the rim and the plateau count."""
    error = (prediction - label).abs()
    contact = label > 0.05
    return error.mean() + (error * contact).sum() / contact.sum().clamp_min(1)


def _predict_depth(
    model: nn.Module,
    rgb: np.ndarray,
    background: tuple[np.ndarray, np.ndarray],
    batch: int = 64,
) -> np.ndarray:
    """(N, 2, h, w) mm predicted depth of every sample (``background`` as :func:`_background`)."""
    out = []
    with torch.inference_mode():
        for start in range(0, len(rgb), batch):
            idx = np.arange(start, min(start + batch, len(rgb)))
            x = depth_inputs(rgb[idx], _background(background, idx))
            pred = model(torch.from_numpy(x.reshape(-1, *x.shape[2:]))).clamp_min(0.0)
            out.append(pred.numpy().reshape(-1, 2, *pred.shape[1:]))
    return np.concatenate(out)


def _train_depth(
    data: dict[str, np.ndarray],
    val: np.ndarray,
    config: TactileTrainConfig,
    out: Path,
    progress: bool,
) -> _Run:
    from tqdm import tqdm

    torch.manual_seed(int(np.random.default_rng([config.seed, 0]).integers(2**62)))
    run = _Run("depth", 0, DepthUNet(config.depth), _DEPTH_LR, config, out)
    rgb, depth_mm = data["rgb"], data["depth_mm"]
    background = (data["background"], data["background_index"])
    train_idx, val_idx = np.flatnonzero(~val), np.flatnonzero(val)
    while not run.finished:
        start = time.perf_counter()
        run.model.train()
        losses = []
        batches = run.batches(len(train_idx))
        bar = tqdm(batches, desc=f"depth epoch {run.epoch + 1}", leave=False, disable=not progress)
        for batch in bar:
            x, y = _depth_batch(rgb, depth_mm, background, torch.from_numpy(train_idx)[batch])
            loss = _depth_loss(run.model(x), y)
            run.optimizer.zero_grad()
            loss.backward()
            run.optimizer.step()
            run.steps += 1
            losses.append(loss.item())
            bar.set_postfix(loss=f"{loss.item():.4f}")
            if config.max_steps is not None and run.steps >= config.max_steps:
                break
        run.model.eval()
        prediction = _predict_depth(
            run.model, rgb[val_idx], (background[0], background[1][val_idx])
        )
        label = _label_depth(depth_mm[val_idx])
        contact = label > 0.05
        error = np.abs(prediction - label)
        metrics = {
            "depth_contact_mae_mm": float(error[contact].mean()) if contact.any() else 0.0,
            "depth_all_mae_mm": float(error.mean()),
        }
        val_loss = float(error.mean() + (error[contact].mean() if contact.any() else 0.0))
        run.end_epoch(float(np.mean(losses)), val_loss, metrics, time.perf_counter() - start)
        if progress:
            print(f"depth epoch {run.epoch}: {metrics}", flush=True)
    return run


def _targets(data: dict[str, np.ndarray], kind: str) -> np.ndarray:
    """(N, 6) float32 targets: displacement [mm, deg] or wrench [N, N·mm]."""
    if kind == "displacement":
        values = data["in_hand"].astype(np.float64)
        # Stored as [t (m), rotation vector (rad)].
        return np.column_stack([1e3 * values[:, :3], DEG_PER_RAD * values[:, 3:]]).astype(
            np.float32
        )
    values = data["wrench"].astype(np.float64)
    return np.column_stack([values[:, :3], 1e3 * values[:, 3:]]).astype(np.float32)


def _marker_metrics(
    kind: str, prediction: np.ndarray, target: np.ndarray, data_val: dict[str, np.ndarray]
) -> dict[str, float]:
    """Held-out errors in physical units (per-sample vector norms, then the mean)."""
    error = prediction - target
    if kind == "displacement":
        return {
            "translation_mae_mm": float(np.linalg.norm(error[:, :3], axis=1).mean()),
            "rotation_mae_deg": float(np.linalg.norm(error[:, 3:], axis=1).mean()),
        }
    real = np.isin(data_val["kind"], _REAL_CONTACT_KINDS)
    detected = np.linalg.norm(prediction[real, :3], axis=1) > CONTACT_THRESHOLD_N
    truth = data_val["in_contact"][real]
    tp = float(np.sum(detected & truth))
    precision = tp / max(1.0, float(detected.sum()))
    recall = tp / max(1.0, float(truth.sum()))
    return {
        "force_mae_n": float(np.linalg.norm(error[:, :3], axis=1).mean()),
        "torque_mae_nmm": float(np.linalg.norm(error[:, 3:], axis=1).mean()),
        "contact_precision": precision,
        "contact_recall": recall,
        "contact_f1": 2 * precision * recall / max(1e-12, precision + recall),
    }


def _train_marker(
    kind: str,
    index: int,
    inputs: tuple[np.ndarray, np.ndarray],
    data: dict[str, np.ndarray],
    val: np.ndarray,
    config: TactileTrainConfig,
    out: Path,
    progress: bool,
) -> _Run:
    from tqdm import tqdm

    torch.manual_seed(int(np.random.default_rng([config.seed, index]).integers(2**62)))
    # The grid is the data's (its pad's), whatever the config says.
    model = MarkerNet(dataclasses.replace(config.marker, grid=tuple(inputs[0].shape[-2:])))
    grid, globals_ = (torch.from_numpy(a) for a in inputs)
    target = _targets(data, kind)
    train_idx, val_idx = np.flatnonzero(~val), np.flatnonzero(val)
    model.target_mean.copy_(torch.from_numpy(target[train_idx].mean(axis=0)))
    model.target_std.copy_(torch.from_numpy(target[train_idx].std(axis=0) + 1e-6))
    run = _Run(kind, index, model, _MARKER_LR, config, out, config.marker_weight_decay)
    target_t = torch.from_numpy(target)
    normal = (target_t - model.target_mean) / model.target_std
    data_val = {key: data[key][val_idx] for key in ("kind", "in_contact")}
    while not run.finished:
        start = time.perf_counter()
        run.model.train()
        losses = []
        batches = run.batches(len(train_idx))
        bar = tqdm(batches, desc=f"{kind} epoch {run.epoch + 1}", leave=False, disable=not progress)
        for batch in bar:
            rows = torch.from_numpy(train_idx)[batch]
            loss = nn.functional.mse_loss(
                model.normalised(grid[rows], globals_[rows]), normal[rows]
            )
            run.optimizer.zero_grad()
            loss.backward()
            run.optimizer.step()
            run.steps += 1
            losses.append(loss.item())
            if config.max_steps is not None and run.steps >= config.max_steps:
                break
        run.model.eval()
        with torch.inference_mode():
            rows = torch.from_numpy(val_idx)
            val_loss = nn.functional.mse_loss(
                model.normalised(grid[rows], globals_[rows]), normal[rows]
            ).item()
            prediction = model(grid[rows], globals_[rows]).numpy()
        metrics = _marker_metrics(kind, prediction, target[val_idx], data_val)
        run.end_epoch(float(np.mean(losses)), val_loss, metrics, time.perf_counter() - start)
        if progress:
            print(f"{kind} epoch {run.epoch}: {metrics}", flush=True)
    return run


SAMPLE_FIELDS = (
    "rgb",
    "depth_mm",
    "marker_shift_px",
    "gap_m",
    "in_hand",
    "wrench",
    "in_contact",
    "kind",
    "object_index",
    "group",
)


#: Grasp ids of the i-th data folder are offset by i times this, so folders never share one.
_GROUP_STRIDE = 10**9


@contextlib.contextmanager
def _open_shard(path: Path):
    """``np.load`` of one shard; a damaged or truncated one is named, with the fix."""
    try:
        with np.load(path, allow_pickle=False) as shard:
            missing = [name for name in (*SAMPLE_FIELDS, "background", "objects")
                       if name not in shard.files]  # fmt: skip
            if missing:
                raise KeyError(", ".join(missing))
            yield shard
    except (OSError, EOFError, KeyError, zipfile.BadZipFile) as error:
        raise ValueError(
            f"tactile data shard {path} is damaged or incomplete ({type(error).__name__}: "
            f"{error}); rerun tacgraph make-tactile-data with the same --out to remake it"
        ) from error


def load_shards(folders: Path | list[Path]) -> dict[str, np.ndarray]:
    """Concatenates every shard in one or more folders (see ``tacgraph_gym.tactile.data``).

    Besides the :data:`SAMPLE_FIELDS`, the result holds the sensors' pooled no-contact
    images: ``background`` (S, 2, h, w, 3) uint8, one row per sensor pair (a shard made with
    one pad for both sides stored a single (h, w, 3) image), and ``background_index`` (N,)
    each sample's row; and the ``objects`` names, which must agree across folders.

    Raises:
        FileNotFoundError: If a folder has no shard.
        ValueError: If no folder is given, or the folders disagree on the objects or the pad.
    """
    folders = [Path(folders)] if isinstance(folders, str | Path) else [Path(f) for f in folders]
    parts: dict[str, list[np.ndarray]] = {name: [] for name in SAMPLE_FIELDS}
    backgrounds: list[np.ndarray] = []
    background_index: list[np.ndarray] = []
    objects: np.ndarray | None = None
    for index, folder in enumerate(folders):
        paths = sorted(folder.glob("shard_*.npz"))
        if not paths:
            raise FileNotFoundError(
                f"no tactile data shards (shard_*.npz) in {folder}; make them with: tacgraph "
                f"make-tactile-data --out {folder}"
            )
        for path in paths:
            with _open_shard(path) as shard:
                for name in SAMPLE_FIELDS:
                    values = shard[name]
                    if name == "group":
                        values = values.astype(np.int64) + index * _GROUP_STRIDE
                    parts[name].append(values)
                if objects is not None and not np.array_equal(objects, shard["objects"]):
                    raise ValueError(f"{path} has other objects than {folders[0]}")
                objects = shard["objects"]
                pair = shard["background"]
                pair = np.stack([pair, pair]) if pair.ndim == 3 else pair
                if backgrounds and pair.shape != backgrounds[0].shape:
                    raise ValueError(f"{path} was made for another pad than {folders[0]}")
                row = next(
                    (i for i, known in enumerate(backgrounds) if np.array_equal(known, pair)),
                    len(backgrounds),
                )
                if row == len(backgrounds):
                    backgrounds.append(pair)
                background_index.append(np.full(len(shard["kind"]), row, dtype=np.int32))
    if not backgrounds or objects is None:
        raise ValueError("no tactile data folder given")
    data = {name: np.concatenate(values) for name, values in parts.items()}
    data["background"], data["objects"] = np.stack(backgrounds), objects
    data["background_index"] = np.concatenate(background_index)
    return data


def _parameters(model: nn.Module) -> int:
    return int(sum(p.numel() for p in model.parameters()))


def train_tactile(
    data_dir: Path | list[Path],
    out: Path,
    config: TactileTrainConfig = TactileTrainConfig(),
    progress: bool = True,
) -> dict[str, Any]:
    """Trains (or resumes) the three models on ``data_dir``; writes them to ``out``.

    Args:
        data_dir: One data folder or several (``tacgraph make-tactile-data``).
        out: Where the weights, logs, checkpoints and summary go.
        config: The run.
        progress: Show progress bars and per-epoch metrics.

    Returns:
        The summary written to ``out/summary.json``: per model its held-out errors (best
        epoch), epochs, steps, seconds and parameter count, and the data set's size.

    Raises:
        FileNotFoundError: If ``data_dir`` has no shards.
    """
    folders = [Path(data_dir)] if isinstance(data_dir, str | Path) else list(map(Path, data_dir))
    out = check_output_dir("--out", out)
    data = load_shards(folders)
    geometry = _geometry_from_manifest(folders[0])
    for folder in folders[1:]:
        if _geometry_from_manifest(folder) != geometry:
            raise ValueError(f"{folder} was made for another pad than {folders[0]}")
    out.mkdir(parents=True, exist_ok=True)
    threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        val = _split(data["group"], config.val_fraction, np.random.default_rng([config.seed, 99]))
        meta = {
            "data": [str(folder) for folder in folders],
            "samples": int(len(data["kind"])),
            "objects": [str(name) for name in data["objects"]],
            "train_config": json.loads(json.dumps(asdict(config))),
        }
        summary = {"samples": meta["samples"], "held_out_samples": int(val.sum()), "models": {}}

        depth_run = _train_depth(data, val, config, out, progress)
        depth_model = depth_run.best_model()
        save_model(out / WEIGHT_FILES["depth"], "depth", depth_model, geometry, meta)
        runs = {"depth": depth_run}

        # The marker models see the trained depth model's depths, as they will in the loop.
        depth_mm = _predict_depth(
            depth_model, data["rgb"], (data["background"], data["background_index"])
        )
        inputs = marker_inputs(
            data["marker_shift_px"],
            depth_at_markers(depth_mm, geometry),
            depth_mm.reshape(len(depth_mm), 2, -1).max(axis=2),
            data["gap_m"],
            geometry,
        )
        for index, kind in enumerate(("displacement", "wrench"), start=1):
            run = _train_marker(kind, index, inputs, data, val, config, out, progress)
            extra = {"contact_threshold_n": CONTACT_THRESHOLD_N} if kind == "wrench" else {}
            save_model(
                out / WEIGHT_FILES[kind], kind, run.best_model(), geometry, {**meta, **extra}
            )
            runs[kind] = run
        for kind, run in runs.items():
            summary["models"][kind] = {
                "held_out": run.best_metrics,
                "epochs": run.epoch,
                "steps": run.steps,
                "seconds": round(run.seconds, 1),
                "parameters": _parameters(run.model),
                "file_bytes": (out / WEIGHT_FILES[kind]).stat().st_size,
            }
        atomic_write(
            out / "summary.json", lambda h: h.write(json.dumps(summary, indent=1)), binary=False
        )
        return summary
    finally:
        torch.set_num_threads(threads)
