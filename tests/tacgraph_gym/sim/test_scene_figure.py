"""The annotated scene: same size, a legend and figures drawn, a true scale bar."""

from __future__ import annotations

import numpy as np
import pytest

from tacgraph_gym.sim.scene_figure import annotate_scene, scale_bar_px
from tacgraph_gym.sim.world import TactileWorld, WorldConfig


@pytest.fixture(scope="module")
def world():
    with TactileWorld(WorldConfig(object="cylinder")) as world:
        world.reset(seed=0)
        yield world


def test_the_scale_bar_is_the_pinhole_length_at_the_target(world):
    target = (0.0, 0.0, 0.04)
    camera = world.scene_camera(640, 480, target_world_m=target)
    # render_scene's camera: 0.3 m from the target, 40° vertical field of view, 480 px high.
    focal_px = 240 / np.tan(np.radians(20))
    assert scale_bar_px(camera, np.array(target), 0.02) == pytest.approx(
        focal_px * 0.02 / 0.3, rel=1e-6
    )


def test_annotations_keep_the_size_and_draw_over_the_corners(world):
    target = (0.0, 0.0, 0.04)
    rgb = world.render_scene(width_px=320, height_px=240, target_world_m=target)
    camera = world.scene_camera(320, 240, target_world_m=target)
    plain = annotate_scene(rgb, camera, "", estimate=False)
    drawn = annotate_scene(
        rgb, camera, "cylinder, t = 1", ["ADD 0.20 mm"], scale_at_world_m=np.array(target),
        poke_direction_world=np.array([0.0, 0.0, -1.0]), poke_end_world_m=np.array(target),
    )  # fmt: skip
    assert drawn.shape == rgb.shape and drawn.dtype == np.uint8
    changed = np.any(drawn != plain, axis=2)
    assert changed[:40, 100:220].any()  # the title
    assert changed[20:60, :80].any()  # the figures' box
    assert changed[200:, :60].any()  # the scale bar
    legend = np.any(plain != rgb, axis=2)
    assert legend[150:, 200:].mean() > 0.05  # the legend, lower right, even with nothing else
