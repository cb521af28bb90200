"""The paper's three tactile networks (section IV-A), in torch, and their configs.

- :class:`DepthUNet`: one pad's RGB image minus its no-contact image -> the gel's indentation
  depth map (the paper's U-Net, trained on the difference image, which it found works better
  than the raw image). The no-contact image rides along as three more channels: a flat press
  only dims the image, by a fraction of each LED's local light, and the net needs that light
  to turn the dimming into a depth. Thresholded and de-projected, it gives the tactile point
  cloud ``P^T``.
- :class:`MarkerNet` as the *displacement* model: both pads' marker fields -> the in-hand
  displacement ``δ_t`` as ``[t (mm), rotation vector (deg)]``, gripper frame.
- :class:`MarkerNet` as the *wrench* model: the same inputs -> the grasp wrench ``w_t`` as
  ``[force (N), torque about the gripper origin (N·mm)]``, gripper frame. The contact flag
  ``b_t`` is its force norm above a threshold (the paper's ``||w_t|| > ε``).

Their inputs are made by :mod:`estimation.tactile.inputs`; the weight files and the pipeline
that runs the three on a pad pair are in :mod:`estimation.tactile.models`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from estimation.config_checks import check_fields
from estimation.tactile.inputs import MARKER_CHANNELS, MARKER_GLOBALS

__all__ = ["DepthUNet", "DepthUNetConfig", "MarkerNet", "MarkerNetConfig"]


@dataclass(frozen=True)
class DepthUNetConfig:
    """A three-level U-Net.

    Attributes:
        channels: Channels per level, finest first.
        in_channels: Input channels: those of :func:`~estimation.tactile.inputs.depth_inputs`.
    """

    channels: tuple[int, int, int] = (16, 32, 64)
    in_channels: int = 6

    def __post_init__(self) -> None:
        check_fields(self, positive=("channels", "in_channels"))


def _block(in_channels: int, out_channels: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, 3, padding=1),
        nn.ReLU(inplace=True),
        nn.Conv2d(out_channels, out_channels, 3, padding=1),
        nn.ReLU(inplace=True),
    )


class DepthUNet(nn.Module):
    """``depth_inputs`` (B, 6, h, w) -> indentation depth (B, h / 2, w / 2) in mm.

    h and w must be even. The output is at half the input's resolution (each output pixel the
    mean depth of a 2 x 2 input block; see :func:`~estimation.tactile.inputs.pool_depth`) and
    not clipped; callers clip it at 0. The inputs are those of
    :func:`~estimation.tactile.inputs.depth_inputs`.
    """

    def __init__(self, config: DepthUNetConfig = DepthUNetConfig()):
        super().__init__()
        c0, c1, c2 = config.channels
        self.config = config
        # A stride-2 first layer: it still sees every input pixel, and the rest of the net
        # runs on a quarter of them (inference for both pads within a few ms on one core).
        self.enc0 = nn.Sequential(
            nn.Conv2d(config.in_channels, c0, 3, stride=2, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(c0, c0, 3, padding=1),
            nn.ReLU(inplace=True),
        )
        self.enc1 = _block(c0, c1)
        self.enc2 = _block(c1, c2)
        self.up1 = nn.Conv2d(c2, c1, 1)
        self.dec1 = _block(2 * c1, c1)
        self.up0 = nn.Conv2d(c1, c0, 1)
        self.dec0 = _block(2 * c0, c0)
        self.head = nn.Conv2d(c0, 1, 1)

    @staticmethod
    def _up(features: torch.Tensor, like: torch.Tensor, project: nn.Module) -> torch.Tensor:
        """Nearest upsampling to ``like``'s size (odd sizes too), then a 1 x 1 projection."""
        return project(nn.functional.interpolate(features, size=like.shape[-2:], mode="nearest"))

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        """(B, 6, h, w) inputs -> (B, h / 2, w / 2) depth, mm."""
        e0 = self.enc0(inputs)
        e1 = self.enc1(nn.functional.max_pool2d(e0, 2))
        e2 = self.enc2(nn.functional.max_pool2d(e1, 2))
        d1 = self.dec1(torch.cat([self._up(e2, e1, self.up1), e1], dim=1))
        d0 = self.dec0(torch.cat([self._up(d1, e0, self.up0), e0], dim=1))
        return self.head(d0)[:, 0]


@dataclass(frozen=True)
class MarkerNetConfig:
    """A small CNN on the (10, rows, cols) marker grid, then an MLP with the global inputs.

    Attributes:
        grid: (rows, cols) of the marker grid.
        conv_channels: Channels of the two 3x3 convolutions.
        hidden: Width of the two hidden MLP layers.
    """

    grid: tuple[int, int] = (7, 9)
    conv_channels: int = 32
    hidden: int = 128

    def __post_init__(self) -> None:
        check_fields(self, positive=("grid", "conv_channels", "hidden"))


class MarkerNet(nn.Module):
    """Marker inputs -> a 6-vector in physical units: the displacement or the wrench.

    The inputs are those of :func:`~estimation.tactile.inputs.marker_inputs`; the outputs'
    units are in the module docstring.

    The targets' mean and standard deviation are buffers: the network regresses normalised
    targets and :meth:`forward` returns physical ones.
    """

    target_mean: torch.Tensor
    target_std: torch.Tensor

    def __init__(self, config: MarkerNetConfig = MarkerNetConfig()):
        super().__init__()
        self.config = config
        c = config.conv_channels
        rows, cols = config.grid
        self.conv = nn.Sequential(
            nn.Conv2d(MARKER_CHANNELS, c, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(c, c, 3, padding=1),
            nn.ReLU(inplace=True),
        )
        self.mlp = nn.Sequential(
            nn.Linear(c * rows * cols + MARKER_GLOBALS, config.hidden),
            nn.ReLU(inplace=True),
            nn.Linear(config.hidden, config.hidden),
            nn.ReLU(inplace=True),
            nn.Linear(config.hidden, 6),
        )
        self.register_buffer("target_mean", torch.zeros(6))
        self.register_buffer("target_std", torch.ones(6))

    def normalised(self, grid: torch.Tensor, globals_: torch.Tensor) -> torch.Tensor:
        """(B, 6) prediction in normalised units (what training regresses)."""
        features = self.conv(grid).flatten(1)
        return self.mlp(torch.cat([features, globals_], dim=1))

    def forward(self, grid: torch.Tensor, globals_: torch.Tensor) -> torch.Tensor:
        """(B, 6) prediction in physical units."""
        return self.normalised(grid, globals_) * self.target_std + self.target_mean
