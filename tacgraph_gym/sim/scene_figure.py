"""A scene render with what a reader needs to read it: a legend, a scale, the error, the poke.

:func:`annotate_scene` draws over an image of :meth:`TactileWorld.render_scene` (the truth
green, the estimate yellow-olive, the contacts red and purple): a legend of those colours, a
20 mm scale bar at the object's depth, a title, a corner box of figures (the estimate's error
in mm), and the poke's direction of motion as an arrow ending at the gripper. The image keeps
its size, so it can stand in for the plain render (the env's ``render()``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tacgraph_gym.sim.overlay import (
    ESTIMATE_CONTACT_RGB,
    ESTIMATE_RGB,
    TRUTH_CONTACT_RGB,
    TRUTH_RGB,
    CameraView,
    project,
)

__all__ = ["POKE_ARROW_M", "SCALE_BAR_M", "annotate_scene", "scale_bar_px"]

#: The scale bar's length, m.
SCALE_BAR_M = 0.02
#: The poke arrow's length in the world, m.
POKE_ARROW_M = 0.04


def annotate_scene(
    rgb: np.ndarray,
    camera: CameraView,
    title: str,
    lines: Sequence[str] = (),
    scale_at_world_m: np.ndarray | None = None,
    poke_direction_world: np.ndarray | None = None,
    poke_end_world_m: np.ndarray | None = None,
    estimate: bool = True,
    legend: bool = True,
) -> np.ndarray:
    """The (H, W, 3) uint8 image ``rgb`` with a legend, a scale bar, a title and figures.

    Args:
        rgb: (H, W, 3) uint8, the render.
        camera: The camera it was rendered with.
        title: One line at the top.
        lines: Figures for the corner box (e.g. the ADD in mm); none: no box.
        scale_at_world_m: (3,) m, world frame: where the 20 mm scale bar is measured (the
            object, so the bar is true at its depth); None: no bar.
        poke_direction_world: (3,) unit direction of the poke's motion, world frame.
        poke_end_world_m: (3,) m, where the arrow ends (the gripper's tip at the poke).
        estimate: The render shows an estimate: its colours join the legend.
        legend: Draw the legend (a render without the overlay has the object's own colour).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    height, width = rgb.shape[:2]
    dpi = 100
    figure = Figure(figsize=(width / dpi, height / dpi), dpi=dpi)
    axis = figure.add_axes((0, 0, 1, 1))
    axis.imshow(rgb)
    axis.set_xlim(0, width)
    axis.set_ylim(height, 0)
    axis.set_axis_off()
    size = max(7.0, width / 80)
    entries = [(TRUTH_RGB, "true object"), (TRUTH_CONTACT_RGB, "true contact")]
    if estimate:
        entries += [(ESTIMATE_RGB, "estimate"), (ESTIMATE_CONTACT_RGB, "estimated contact")]
    handles = [Patch(color=np.array(colour) / 255, label=label) for colour, label in entries]
    if legend:
        axis.legend(handles=handles, loc="lower right", fontsize=size, framealpha=0.85)
    axis.text(width / 2, 0.02 * height, title, ha="center", va="top", fontsize=size * 1.15,
              bbox={"facecolor": "white", "alpha": 0.85, "edgecolor": "none"})  # fmt: skip
    if lines:
        axis.text(0.015 * width, 0.10 * height, "\n".join(lines), ha="left", va="top",
                  fontsize=size, family="monospace",
                  bbox={"facecolor": "white", "alpha": 0.85, "edgecolor": "0.6"})  # fmt: skip
    if scale_at_world_m is not None:
        _scale_bar(axis, camera, np.asarray(scale_at_world_m, float), size)
    if poke_direction_world is not None and poke_end_world_m is not None:
        end = np.asarray(poke_end_world_m, float)
        start = end - POKE_ARROW_M * np.asarray(poke_direction_world, float)
        tail, head = project(camera, start), project(camera, end)
        if tail is not None and head is not None:
            axis.annotate("", xy=tuple(head), xytext=tuple(tail),
                          arrowprops={"arrowstyle": "-|>", "color": "#1565c0", "lw": 2.5,
                                      "mutation_scale": 18})  # fmt: skip
            axis.text(tail[0], tail[1], "poke", color="#1565c0", fontsize=size, ha="right",
                      va="bottom", fontweight="bold",
                      bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "none"})  # fmt: skip
    canvas = FigureCanvasAgg(figure)
    canvas.draw()
    return np.ascontiguousarray(np.asarray(canvas.buffer_rgba())[..., :3])


def scale_bar_px(camera: CameraView, world_p: np.ndarray, length_m: float) -> float | None:
    """How many px ``length_m`` spans across the view at the (3,) world point; None behind."""
    view = np.asarray(camera.view, float).reshape(4, 4).T  # column-major, world -> camera
    right_world = view[0, :3]  # the camera's x axis, world frame
    a, b = project(camera, world_p), project(camera, world_p + length_m * right_world)
    if a is None or b is None:
        return None
    return float(np.linalg.norm(b - a))


def _scale_bar(axis, camera: CameraView, world_p: np.ndarray, size: float) -> None:
    """A bar of SCALE_BAR_M, as long as that length across the view at ``world_p``."""
    length_px = scale_bar_px(camera, world_p, SCALE_BAR_M)
    if length_px is None:
        return
    width, height = camera.size_px
    x0, y0 = 0.03 * width, 0.95 * height
    axis.plot([x0, x0 + length_px], [y0, y0], color="black", lw=3, solid_capstyle="butt")
    axis.text(x0, y0 - 0.012 * height, f"{SCALE_BAR_M * 1e3:g} mm at the object",
              ha="left", va="bottom", fontsize=size,
              bbox={"facecolor": "white", "alpha": 0.7, "edgecolor": "none"})  # fmt: skip
