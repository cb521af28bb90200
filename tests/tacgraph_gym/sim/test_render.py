"""Object galleries: every object drawn, at one scale, into a small palette PNG."""

from __future__ import annotations

import numpy as np
from PIL import Image

from tacgraph_gym.sim.render import render_gallery


def test_gallery_draws_each_object_in_its_own_tile(tmp_path):
    path = render_gallery(
        ["cylinder", "procedural-test-002"], tmp_path / "pegs.png", columns=2, titles=["a", "b"]
    )
    image = Image.open(path)
    assert image.mode == "P"  # quantised: small enough to commit
    rgb = np.asarray(image.convert("RGB")).astype(int)
    # The objects are blue on white: both halves of the picture hold some object.
    blue = (rgb[..., 2] - rgb[..., 0]) > 60
    half = rgb.shape[1] // 2
    assert blue[:, :half].mean() > 0.01 and blue[:, half:].mean() > 0.01
