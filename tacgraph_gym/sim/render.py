"""Pictures for a person to look at: an episode (``tacgraph render``) and object galleries.

For the rest grasp and each of the paper's pokes: the scene with TacGraph's estimate (on the
default tactile source) over the truth, a legend, a scale bar, the estimate's error and the
poke's direction (:mod:`tacgraph_gym.sim.scene_figure`), then the open-loop insertion from the
last estimate at the end of its descent, with its outcome; both pads' raw RGB images; and one
panel per step with each pad's RGB, depth and marker field, a mm scale and the pad's axes. A
gallery draws objects side by side at one scale, tip down (``docs/images/procedural_pegs.png``).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pybullet as pb
from matplotlib.figure import Figure
from PIL import Image

from estimation.geometry.se3 import transform_points
from estimation.validate import check_output_dir, check_seed
from tacgraph_gym.sim.bullet import BulletSim
from tacgraph_gym.sim.camera import CameraConfig, view_projection
from tacgraph_gym.sim.objects import load_object
from tacgraph_gym.sim.poke_catalogue import PAPER_POKES
from tacgraph_gym.sim.pokes import Poke
from tacgraph_gym.sim.scene_figure import annotate_scene
from tacgraph_gym.sim.world import Frame, TactileWorld, WorldConfig
from tacgraph_gym.tactile.pad import GelPadConfig

if TYPE_CHECKING:
    from tacgraph_gym.envs.episode import EpisodeStep
    from tacgraph_gym.sim.insertion import InsertionResult

__all__ = ["ARROW_SCALE", "render_episode", "render_gallery"]

#: Marker arrows are drawn this many times longer than the shift, in every frame.
ARROW_SCALE = 1.5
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
    from estimation.registry import make_estimator
    from tacgraph_gym.envs.episode import EpisodeRunner
    from tacgraph_gym.tactile.source import default_tactile_source, make_tactile_source

    check_seed("--seed", seed)
    out = check_output_dir("--out", out_dir)
    paths: list[Path] = []
    with TactileWorld(WorldConfig(object=object_spec)) as world:
        tactile = default_tactile_source()
        runner = EpisodeRunner(world, make_tactile_source(tactile), make_estimator("tacgraph"))
        rng = np.random.default_rng(seed)
        steps = [runner.reset(seed, rng, np.random.default_rng([seed, 1]))]
        paths.append(_save(_scene(world, steps[0], None, tactile), out / "scene_rest.png"))
        for index, poke in enumerate(PAPER_POKES, start=1):
            steps.append(runner.poke(poke))
            scene = _scene(world, steps[-1], (index, poke), tactile)
            paths.append(_save(scene, out / f"scene_poke{index}.png"))
        insertion = runner.insert()
        paths.append(_save(_insertion_scene(world, insertion, steps[-1]), out / "scene_insert.png"))
        frames = [step.frame for step in steps]
        for frame in frames:
            label = "rest" if frame.t == 0 else f"poke{frame.t}"
            for side in ("left", "right"):
                reading = getattr(frame, side)
                paths.append(_save(reading.rgb, out / f"{side}_rgb_{label}.png"))
            panel = out / f"pads_{label}.png"
            paths.append(_pad_panel(frame, world.object.name, world.config.pad, panel))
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


def _scene(
    world: TactileWorld, step: EpisodeStep, poke: tuple[int, Poke] | None, tactile: str
) -> np.ndarray:
    """The step's scene, the estimate over the truth, annotated (see the module docstring)."""
    frame, estimate = step.frame, step.estimate
    center = transform_points(frame.truth.world_T_object, world.object.mesh.centroid)
    # Aimed a little above the object, so the gripper's top stays in view; from the side the
    # fingers are edge-on, so they hide little of the object between them.
    target = (float(center[0]), float(center[1]), float(center[2]) + 0.02)
    camera = CameraConfig(distance_m=0.3, yaw_deg=10.0, pitch_deg=-20.0)
    rgb = world.render_scene(
        frame, camera=camera, target_world_m=target,
        estimate_world_T_object=estimate.world_T_object,
        estimate_contact_world=estimate.contact_point_world,
    )  # fmt: skip
    errors = step.errors
    lines = [f"ADD      {errors.add_mm:6.2f} mm"]
    if errors.contact_error_mm is not None:
        lines.append(f"contact  {errors.contact_error_mm:6.2f} mm")
    if errors.force_error_n is not None:
        lines.append(f"force    {errors.force_error_n:6.2f} N")
    what = "rest grasp" if poke is None else f"paper poke {poke[0]}"
    title = f"{world.object.name}, t = {frame.t}: {what} (TacGraph on {tactile} inputs)"
    return annotate_scene(
        rgb,
        world.scene_camera(rgb.shape[1], rgb.shape[0], camera, target),
        title,
        lines,
        scale_at_world_m=center,
        poke_direction_world=None if poke is None else poke[1].direction_world,
        poke_end_world_m=None if poke is None else frame.world_T_gripper[:3, 3],
    )


def _insertion_scene(
    world: TactileWorld, insertion: InsertionResult, last: EpisodeStep
) -> np.ndarray:
    """The end of the insertion's descent: the object over or in the hole, and the outcome."""
    hole = world.fixture.world_T_hole[:3, 3]
    target = (float(hole[0]), float(hole[1]), float(hole[2]) + 0.03)
    camera = CameraConfig(distance_m=0.3, yaw_deg=10.0, pitch_deg=-25.0)
    rgb = world.render_scene(camera=camera, target_world_m=target)
    outcome = "inserted" if insertion.success else "missed"
    return annotate_scene(
        rgb,
        world.scene_camera(rgb.shape[1], rgb.shape[0], camera, target),
        f"{world.object.name}: {outcome}, open loop from the estimate after {last.frame.t} pokes",
        [
            f"peak force {insertion.max_force_n:5.1f} N",
            f"tip depth  {1e3 * insertion.depth_m:5.1f} mm",
            f"final ADD  {last.errors.add_mm:5.2f} mm",
        ],  # fmt: skip
        scale_at_world_m=np.asarray(target),
        estimate=False,
        legend=False,
    )


def _save(rgb: np.ndarray, path: Path) -> Path:
    Image.fromarray(rgb).save(path)
    return path


def _pad_panel(frame: Frame, name: str, pad: GelPadConfig, path: Path) -> Path:
    """Each pad's RGB image, depth map and marker field, one row per pad.

    Every panel carries a 5 mm scale bar and the pad's axes as the gripper frame names them;
    the marker arrows are drawn at :data:`ARROW_SCALE` times their length in every frame, with
    a key, so frames compare.
    """
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    # A bare Figure draws with Agg and touches no pyplot state (no GUI backend, no globals).
    figure = Figure(figsize=(12, 6.6), constrained_layout=True)
    axes = figure.subplots(2, 3)
    max_depth_mm = max(frame.left.depth_m.max(), frame.right.depth_m.max(), 1e-4) * 1e3
    px_per_mm = pad.resolution_px[1] / (pad.size_m[1] * 1e3)  # columns span size_m[1]
    for row, side in enumerate(("left", "right")):
        reading = getattr(frame, side)
        axes[row, 0].imshow(reading.rgb)
        axes[row, 0].set_title(f"{side} pad: RGB")
        _pad_axes(axes[row, 0], reading.gripper_T_pad)
        image = axes[row, 1].imshow(
            reading.depth_m * 1e3, cmap="viridis", vmin=0, vmax=max_depth_mm
        )
        axes[row, 1].set_title(f"{side} pad: depth (mm), {len(reading.points_gripper)} contact px")
        figure.colorbar(image, ax=axes[row, 1], shrink=0.8)
        axes[row, 2].imshow(reading.rgb, alpha=0.35)
        rest, shift = reading.marker_rest_px, reading.marker_shift_px
        peak = np.linalg.norm(shift, axis=1).max()
        arrows = axes[row, 2].quiver(
            rest[:, 0],
            rest[:, 1],
            shift[:, 0] * ARROW_SCALE,
            shift[:, 1] * ARROW_SCALE,
            color="crimson",
            angles="xy",
            scale_units="xy",
            scale=1.0,
            width=0.006,
        )
        key_px = 5.0
        axes[row, 2].quiverkey(
            arrows, 0.50, 0.06, key_px * ARROW_SCALE,
            f"{key_px:g} px ({key_px / px_per_mm:.2f} mm)", labelpos="E", coordinates="axes",
            fontproperties={"size": 8},
        )  # fmt: skip
        axes[row, 2].set_title(f"{side} pad: marker shift ×{ARROW_SCALE:g} (max {peak:.2f} px)")
        for axis, color in zip(axes[row], ("white", "white", "black"), strict=True):
            axis.set_xticks([])
            axis.set_yticks([])
            bar = AnchoredSizeBar(
                axis.transData, 5 * px_per_mm, "5 mm", "lower left", pad=0.3, color=color,
                frameon=False, size_vertical=1.5, fontproperties={"size": 8},
            )  # fmt: skip
            axis.add_artist(bar)
    truth = frame.truth
    if truth.contact_force_world is not None:
        force = np.linalg.norm(truth.contact_force_world)
        status = f"external contact, |f| = {force:.2f} N"
    else:
        status = "no external contact"
    delta_mm = np.linalg.norm(truth.in_hand_T[:3, 3]) * 1e3
    figure.suptitle(
        f"{name}, t = {frame.t}: {status}; in-hand displacement {delta_mm:.2f} mm "
        "(depth: the grasp's own contact with the pads)"
    )
    figure.savefig(path, dpi=90)
    return path


def _pad_axes(axis, gripper_T_pad: np.ndarray) -> None:
    """Arrows along the image's columns and rows, named by the gripper axis each follows."""
    names = []
    for column in (0, 1):  # pad x along the image columns, pad y along its rows
        direction = gripper_T_pad[:3, column]
        index = int(np.argmax(np.abs(direction)))
        names.append(f"{'+' if direction[index] > 0 else '−'}{'xyz'[index]}")
    origin = (0.80, 0.93)
    style = {"arrowstyle": "->", "color": "white", "lw": 1.4}
    axis.annotate("", xy=(0.97, 0.93), xytext=origin, xycoords="axes fraction", arrowprops=style)
    axis.annotate("", xy=(0.80, 0.73), xytext=origin, xycoords="axes fraction", arrowprops=style)
    text = {"color": "white", "fontsize": 8, "xycoords": "axes fraction"}
    axis.annotate(f"gripper {names[0]}", xy=(0.60, 0.955), **text)
    axis.annotate(f"gripper {names[1]}", xy=(0.62, 0.66), **text)
