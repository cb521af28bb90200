"""Pictures of an episode for a person to look at: ``tacgraph render``.

For the rest grasp and each of the paper's pokes: the scene, both pads' raw RGB images, and
one panel per step with each pad's RGB, depth and marker field.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from PIL import Image

from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.sim.world import Frame, TactileWorld, WorldConfig

__all__ = ["MAX_ARROW_SCALE", "render_episode"]

#: Marker arrows are drawn at most this many times longer than the shift, so 1 px reads;
#: large fields are drawn shorter so the longest arrow spans about one marker pitch.
MAX_ARROW_SCALE = 5.0


def render_episode(
    object_spec: str | os.PathLike, seed: int, out_dir: str | os.PathLike
) -> list[Path]:
    """Grasps ``object_spec`` with ``seed``, does the paper's pokes and writes PNGs.

    Returns:
        The paths written, in order.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    with TactileWorld(WorldConfig(object=object_spec)) as world:
        frames = [world.reset(seed=seed)]
        paths.append(_save(world.render_scene(frames[0]), out / "scene_rest.png"))
        for index, poke in enumerate(PAPER_POKES, start=1):
            frames.append(world.poke(poke))
            paths.append(_save(world.render_scene(frames[-1]), out / f"scene_poke{index}.png"))
        for frame in frames:
            label = "rest" if frame.t == 0 else f"poke{frame.t}"
            for side in ("left", "right"):
                reading = getattr(frame, side)
                paths.append(_save(reading.rgb, out / f"{side}_rgb_{label}.png"))
            paths.append(_pad_panel(frame, world.object.name, out / f"pads_{label}.png"))
    return paths


def _save(rgb: np.ndarray, path: Path) -> Path:
    Image.fromarray(rgb).save(path)
    return path


def _pad_panel(frame: Frame, name: str, path: Path) -> Path:
    """Each pad's RGB image, depth map and marker field, one row per pad."""
    # A bare Figure draws with Agg and touches no pyplot state (no GUI backend, no globals).
    figure = Figure(figsize=(12, 6.4), constrained_layout=True)
    axes = figure.subplots(2, 3)
    max_depth_mm = max(frame.left.depth_m.max(), frame.right.depth_m.max(), 1e-4) * 1e3
    for row, side in enumerate(("left", "right")):
        reading = getattr(frame, side)
        axes[row, 0].imshow(reading.rgb)
        axes[row, 0].set_title(f"{side} pad: RGB")
        image = axes[row, 1].imshow(
            reading.depth_m * 1e3, cmap="viridis", vmin=0, vmax=max_depth_mm
        )
        axes[row, 1].set_title(f"{side} pad: depth (mm), {len(reading.points_gripper)} contact px")
        figure.colorbar(image, ax=axes[row, 1], shrink=0.8)
        axes[row, 2].imshow(reading.rgb, alpha=0.35)
        rest, shift = reading.marker_rest_px, reading.marker_shift_px
        peak = np.linalg.norm(shift, axis=1).max()
        pitch_px = np.diff(np.unique(rest[:, 0]))[0]  # marker spacing along the columns
        scale = min(MAX_ARROW_SCALE, pitch_px / peak) if peak > 0 else MAX_ARROW_SCALE
        axes[row, 2].quiver(
            rest[:, 0],
            rest[:, 1],
            shift[:, 0] * scale,
            shift[:, 1] * scale,
            color="crimson",
            angles="xy",
            scale_units="xy",
            scale=1.0,
            width=0.006,
        )
        axes[row, 2].set_title(f"{side} pad: marker shift x{scale:.1f} (max {peak:.2f} px)")
        for axis in axes[row]:
            axis.set_xticks([])
            axis.set_yticks([])
    truth = frame.truth
    if truth.contact_force_world is not None:
        force = np.linalg.norm(truth.contact_force_world)
        status = f"contact, |f| = {force:.2f} N"
    else:
        status = "no contact"
    delta_mm = np.linalg.norm(truth.in_hand_T[:3, 3]) * 1e3
    figure.suptitle(f"{name}, t = {frame.t}: {status}; in-hand displacement {delta_mm:.2f} mm")
    figure.savefig(path, dpi=90)
    return path
