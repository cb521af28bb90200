"""Pokes: short guarded moves of the held object into the known environment.

A poke tilts the gripper away from vertical by ``tilt_rad`` toward the azimuth
``azimuth_rad`` (world xy-plane, from +x toward +y) and moves it along its own approach axis
(gripper +z) so that the object's leading point heads for ``target_xy_m`` on the environment.
It stops when the grasp force reaches ``force_threshold_n`` or after ``travel_limit_m``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from estimation.se3 import check_finite
from tacgraph_gym.environment import EnvironmentConfig

#: Largest tilt a poke may have, rad.
MAX_TILT_RAD = np.deg2rad(35.0)
#: The default aim region ((x_min, x_max), (y_min, y_max)) in m: the plate in front of the
#: step's wall at x = 0, the wall's top edge and the step's top (see environment.py).
DEFAULT_POKE_REGION_M = EnvironmentConfig().poke_region_m()
#: Length of the action vector that :meth:`Poke.from_action` takes.
POKE_ACTION_DIM = 4
#: World rotation of the gripper at home: approach axis (gripper +z) down, closing axis +y.
WORLD_R_GRIPPER_HOME = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
#: Every poke starts this far back from its target along its approach axis, m: well clear of
#: the environment whatever the object and the grasp.
POKE_START_DISTANCE_M = 0.2


@dataclass(frozen=True)
class Poke:
    """One poke: a guarded move of the gripper, defined in gripper terms only.

    The gripper tilts by ``tilt_rad`` from vertical toward ``azimuth_rad`` and moves along its
    own approach axis (gripper +z), which is aimed at the point of the environment under
    ``target_xy_m``; it starts ``POKE_START_DISTANCE_M`` back from that point and stops when
    the grasp force reaches ``force_threshold_n`` or after ``travel_limit_m`` past it. Where
    the held object touches, and after how much travel, depends on the object's true pose in
    hand: that is what a poke measures. Angles in rad, lengths in m, world frame.
    """

    tilt_rad: float
    azimuth_rad: float
    target_xy_m: tuple[float, float]
    force_threshold_n: float = 3.0
    travel_limit_m: float = 0.02

    def __post_init__(self):
        check_finite("Poke.tilt_rad", self.tilt_rad, ())
        check_finite("Poke.azimuth_rad", self.azimuth_rad, ())
        check_finite("Poke.target_xy_m", self.target_xy_m, (2,))
        check_finite("Poke.force_threshold_n", self.force_threshold_n, ())
        check_finite("Poke.travel_limit_m", self.travel_limit_m, ())
        if not 0.0 <= self.tilt_rad <= MAX_TILT_RAD + 1e-9:
            raise ValueError(
                f"Poke.tilt_rad must be in [0, {MAX_TILT_RAD:.3f}] rad, got {self.tilt_rad}"
            )
        if self.force_threshold_n <= 0 or self.travel_limit_m <= 0:
            raise ValueError("Poke.force_threshold_n and Poke.travel_limit_m must be positive")

    @property
    def direction_world(self) -> np.ndarray:
        """(3,) unit direction of motion: world -z tilted toward the azimuth."""
        s = np.sin(self.tilt_rad)
        return np.array(
            [s * np.cos(self.azimuth_rad), s * np.sin(self.azimuth_rad), -np.cos(self.tilt_rad)]
        )

    def world_R_gripper(self) -> np.ndarray:
        """(3, 3) the gripper's orientation during the poke: home, tilted toward the azimuth."""
        axis = np.cross([0.0, 0.0, -1.0], self.direction_world)
        norm = np.linalg.norm(axis)
        axis = axis / norm if norm > 1e-12 else np.array([1.0, 0.0, 0.0])
        return Rotation.from_rotvec(axis * self.tilt_rad).as_matrix() @ WORLD_R_GRIPPER_HOME

    def start_pose(self, target_world_m) -> np.ndarray:
        """(4, 4) world_T_gripper where the poke starts, given the (3,) target point on the
        environment surface: the approach axis through the target, ``POKE_START_DISTANCE_M``
        back from it. A pure function of the poke, so a policy can predict it."""
        start = np.eye(4)
        start[:3, :3] = self.world_R_gripper()
        start[:3, 3] = (
            np.asarray(target_world_m, float) - self.direction_world * POKE_START_DISTANCE_M
        )
        return start

    @classmethod
    def from_action(
        cls,
        action,
        region_m=DEFAULT_POKE_REGION_M,
        force_threshold_n: float = 3.0,
    ) -> Poke:
        """Maps an action in [-1, 1]^4 to a poke.

        ``action = [tilt, azimuth, target_x, target_y]``: tilt from 0 (vertical) to
        ``MAX_TILT_RAD``, azimuth from -pi to pi, the target over ``region_m``.

        Raises:
            ValueError: If the action has the wrong shape, is not finite, or leaves [-1, 1].
        """
        a = check_finite("poke action", action, (POKE_ACTION_DIM,))
        if np.any(np.abs(a) > 1.0 + 1e-6):
            raise ValueError(f"poke action must lie in [-1, 1]^{POKE_ACTION_DIM}, got {a}")
        a = np.clip(a, -1.0, 1.0)
        (x0, x1), (y0, y1) = region_m
        return cls(
            tilt_rad=float((a[0] + 1) / 2 * MAX_TILT_RAD),
            azimuth_rad=float(a[1] * np.pi),
            target_xy_m=(
                float(x0 + (a[2] + 1) / 2 * (x1 - x0)),
                float(y0 + (a[3] + 1) / 2 * (y1 - y0)),
            ),
            force_threshold_n=force_threshold_n,
        )


#: The paper's protocol: three angled pokes into the environment, each made to touch at one
#: place (the paper's single-contact assumption): the tip onto the plate in front of the
#: step's wall, leaning away from it; onto the step's top near its edge, leaning toward +x;
#: and onto the step's top from the side, leaning toward +y.
PAPER_POKES: tuple[Poke, ...] = (
    Poke(tilt_rad=float(np.deg2rad(20.0)), azimuth_rad=float(np.pi), target_xy_m=(-0.015, 0.0)),
    Poke(tilt_rad=float(np.deg2rad(25.0)), azimuth_rad=0.0, target_xy_m=(0.025, -0.012)),
    Poke(tilt_rad=float(np.deg2rad(20.0)), azimuth_rad=float(np.pi / 2), target_xy_m=(0.02, 0.01)),
)
