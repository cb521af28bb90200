"""Pictures for a person to look at: an episode (``tacgraph render``) and object galleries.

For the rest grasp and each of the paper's pokes: the scene, both pads' raw RGB images, and
one panel per step with each pad's RGB, depth and marker field. A gallery draws objects side
by side at one scale, tip down (``docs/images/procedural_pegs.png``).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pybullet as pb
from matplotlib.figure import Figure
from PIL import Image

from estimation.validate import check_output_dir
from tacgraph_gym.sim.bullet import BulletSim
from tacgraph_gym.sim.camera import CameraConfig, view_projection
from tacgraph_gym.sim.objects import load_object
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.sim.world import Frame, TactileWorld, WorldConfig

__all__ = ["MAX_ARROW_SCALE", "render_episode", "render_gallery"]

#: Marker arrows are drawn at most this many times longer than the shift, so 1 px reads;
#: large fields are drawn shorter so the longest arrow spans about one marker pitch.
MAX_ARROW_SCALE = 5.0
# A gallery tile (H, W) in px, and the objects' colour.
_GALLERY_TILE_PX = (280, 200)
_GALLERY_RGBA = (0.35, 0.55, 0.8, 1.0)


def render_episode(
    object_spec: str | os.PathLike, seed: int, out_dir: str | os.PathLike
) -> list[Path]:
    """Grasps ``object_spec`` with ``seed``, does the paper's pokes and writes PNGs.

    Returns:
        The paths written, in order.
    """
    out = check_output_dir("--out", out_dir)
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


def render_gallery(
    object_specs: Sequence[str | os.PathLike],
    out_path: str | os.PathLike,
    columns: int = 6,
    titles: Sequence[str] | None = None,
) -> Path:
    """Draws objects side by side, tip down, all at one scale, and writes a palette PNG.

    Each object is rendered alone with the CPU TinyRenderer, flat shaded, from the same
    camera distance, so the tiles compare sizes.

    Args:
        object_specs: Names or mesh paths, as :func:`~tacgraph_gym.sim.objects.load_object`
            takes them.
        out_path: The PNG to write.
        columns: Objects per row.
        titles: One caption per object; default the object names.

    Returns:
        The path written.
    """
    models = [load_object(spec) for spec in object_specs]
    titles = [model.name for model in models] if titles is None else list(titles)
    top_m = max(float(model.mesh.bounds[1, 2]) for model in models)
    camera = CameraConfig(distance_m=0.26, yaw_deg=30.0, pitch_deg=-50.0, fov_deg=24.0)
    height_px, width_px = _GALLERY_TILE_PX
    rows = -(-len(models) // columns)
    # A bare Figure draws with Agg and touches no pyplot state (no GUI backend, no globals).
    figure = Figure(figsize=(1.6 * columns, 2.2 * rows), constrained_layout=True)
    for index, (model, title) in enumerate(zip(models, titles, strict=True)):
        flat = model.mesh.copy()
        flat.unmerge_vertices()  # one normal per face: flat shading shows the edges
        sim = BulletSim()
        try:
            sim.add_visual_mesh("object", flat, _GALLERY_RGBA)
            view, _ = view_projection(camera, (0.0, 0.0, top_m / 2))
            projection = pb.computeProjectionMatrixFOV(
                camera.fov_deg, width_px / height_px, camera.near_m, camera.far_m
            )
            rgb, _, _ = sim.camera_image(view, projection, width_px, height_px)
        finally:
            sim.close()
        axis = figure.add_subplot(rows, columns, index + 1)
        axis.imshow(rgb)
        axis.set_title(title, fontsize=7)
        axis.set_axis_off()
    path = Path(out_path)
    figure.savefig(path, dpi=100)
    # A 64-colour palette keeps the flat-shaded picture small.
    Image.open(path).convert("RGB").quantize(64).save(path, optimize=True)
    return path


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
