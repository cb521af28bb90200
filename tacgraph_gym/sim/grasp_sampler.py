"""Random grasps a parallel-jaw gripper with two gel pads could make.

A grasp puts both pads flat on opposite sides of the object: the closing axis (gripper +y)
is perpendicular to the insertion axis (object -z), the gripper is rotated by a random tilt
about the closing axis, and the object is offset along its axis and sideways. The two gels
press ``squeeze_m`` (0.5–1.5 mm) into the object's two outermost points along the closing
axis *under the pads*; a grasp is kept only if each pad touches a real patch (not an edge or
a vertex), the fingers and palm clear the object, and enough of the object sticks out past
the fingertips to go into the insertion hole.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.spatial.transform import Rotation

from estimation.config_checks import check_fields
from estimation.geometry.se3 import make_pose, transform_points
from tacgraph_gym.sim.objects import ObjectModel

__all__ = ["Grasp", "GraspSampler", "GripperConfig"]

# Spacing of the rays that find the object's surface under each pad, m.
_PAD_GRID_STEP_M = 0.001


@dataclass(frozen=True)
class GripperConfig:
    """A WSG-50-like parallel gripper with GelSight-Mini pads. Lengths in m, gripper frame.

    The pads' sensing area is centred on the gripper origin and spans ``pad_size_m`` along
    gripper (x, z); it must match the pad renderer's ``GelPadConfig.size_m`` (rows, cols).

    Attributes:
        max_opening_m: Widest finger opening.
        pad_size_m: (along gripper x, along gripper z) of each pad's sensing area.
        finger_width_m: Finger extent along gripper x.
        finger_thickness_m: Finger extent along the closing axis, behind the gel.
        fingertip_margin_m: Finger length beyond the sensing area's tip end.
        finger_length_m: Finger length along gripper z, fingertip to palm.
        palm_thickness_m: Palm extent along gripper z.
        squeeze_range_m: (low, high) of how far each gel is pressed into the object.
        tilt_range_rad: (low, high) of the gripper's tilt about its closing axis.
        lateral_offset_m: Largest sideways offset of the grasp centre along gripper x.
        height_span_m: Range of grasp heights along the object axis above the lowest one.
        min_protrusion_m: How far the object must stick out past the fingertips.
        min_patch_area_m2: Smallest contact patch a pad must touch.
        max_attempts: Draws before the sampler gives up.
    """

    max_opening_m: float = 0.07
    pad_size_m: tuple[float, float] = (0.018, 0.024)
    finger_width_m: float = 0.022
    finger_thickness_m: float = 0.014
    fingertip_margin_m: float = 0.003
    finger_length_m: float = 0.075
    palm_thickness_m: float = 0.02
    squeeze_range_m: tuple[float, float] = (0.0005, 0.0015)
    tilt_range_rad: tuple[float, float] = (-0.3, 0.3)
    lateral_offset_m: float = 0.002
    height_span_m: float = 0.02
    min_protrusion_m: float = 0.026
    min_patch_area_m2: float = 2e-5
    max_attempts: int = 300

    @property
    def fingertip_z_m(self) -> float:
        """Gripper z of the fingertips."""
        return self.pad_size_m[1] / 2 + self.fingertip_margin_m

    @property
    def palm_z_m(self) -> float:
        """Gripper z of the palm's inner face."""
        return self.fingertip_z_m - self.finger_length_m

    def __post_init__(self) -> None:
        check_fields(
            self,
            positive=("max_opening_m", "pad_size_m", "finger_width_m", "finger_thickness_m",
                      "finger_length_m", "palm_thickness_m", "max_attempts"),
            non_negative=("fingertip_margin_m", "squeeze_range_m", "lateral_offset_m",
                          "height_span_m", "min_protrusion_m"),
            ordered=("squeeze_range_m", "tilt_range_rad"),
        )  # fmt: skip


@dataclass(frozen=True)
class Grasp:
    """One grasp.

    Attributes:
        gripper_T_object_rest: (4, 4) the rest pose o_r.
        gap_m: Distance between the two undeformed gel surfaces.
        squeeze_m: How far each gel is pressed into the object at rest.
        tilt_rad: Rotation of the gripper about its closing axis, from insertion-axis-aligned.
        closing_angle_rad: Azimuth of the closing axis in the object's xy-plane.
    """

    gripper_T_object_rest: np.ndarray
    gap_m: float
    squeeze_m: float
    tilt_rad: float
    closing_angle_rad: float


class GraspSampler:
    """Samples grasps of one object; all randomness comes from the Generator passed in."""

    def __init__(self, obj: ObjectModel, config: GripperConfig = GripperConfig()):
        self.obj = obj
        self.config = config
        grid_step_m = _PAD_GRID_STEP_M
        half_x, half_z = config.pad_size_m[0] / 2, config.pad_size_m[1] / 2
        xs = np.arange(-half_x + grid_step_m / 2, half_x, grid_step_m)
        zs = np.arange(-half_z + grid_step_m / 2, half_z, grid_step_m)
        grid_x, grid_z = np.meshgrid(xs, zs, indexing="ij")
        self._pad_grid = np.stack([grid_x.ravel(), grid_z.ravel()], axis=1)
        self._cell_area_m2 = grid_step_m**2

    @cached_property
    def _surface_points(self) -> np.ndarray:
        """(N, 3) object-frame points on the surface, for finger and palm clearance."""
        points, _ = self.obj.mesh.sample(4000, return_index=True, seed=0)
        return np.vstack([points, self.obj.mesh.vertices])

    @cached_property
    def _side_normal_angles(self) -> tuple[np.ndarray, np.ndarray]:
        """Azimuths of the object's side-face normals and their area weights."""
        normals, areas = self.obj.mesh.face_normals, self.obj.mesh.area_faces
        side = np.abs(normals[:, 2]) < 0.3
        if not side.any():
            return np.zeros(1), np.ones(1)
        angles = np.arctan2(normals[side, 1], normals[side, 0])
        return angles, areas[side] / areas[side].sum()

    def _propose_angle(self, rng: np.random.Generator) -> float:
        # Flat faces are where a parallel gripper lands; bias the closing axis toward them
        # (pointing the closing axis against a face normal) and keep some uniform proposals.
        if rng.random() < 0.3:
            return float(rng.uniform(-np.pi, np.pi))
        angles, weights = self._side_normal_angles
        angle = angles[rng.choice(len(angles), p=weights)] + np.pi
        return float(angle + rng.normal(0.0, np.deg2rad(1.0)))

    def sample(self, rng: np.random.Generator) -> Grasp:
        """Draws grasps until one is valid.

        Raises:
            RuntimeError: If no valid grasp is found in ``max_attempts`` tries (the object is
                too thin, too wide or too short for the gripper).
        """
        for _ in range(self.config.max_attempts):
            grasp = self._try(rng)
            if grasp is not None:
                return grasp
        raise RuntimeError(
            f"no valid grasp of {self.obj.name!r} in {self.config.max_attempts} attempts: the "
            "object must have two opposite faces a pad can lie on, fit the "
            f"{self.config.max_opening_m * 1e3:.0f} mm opening, and stick out at least "
            f"{self.config.min_protrusion_m * 1e3:.0f} mm past the fingertips"
        )

    def _try(self, rng: np.random.Generator) -> Grasp | None:
        cfg = self.config
        angle = self._propose_angle(rng)
        tilt = float(rng.uniform(*cfg.tilt_range_rad))
        squeeze = float(rng.uniform(*cfg.squeeze_range_m))
        height_u = float(rng.random())
        lateral = float(rng.uniform(-cfg.lateral_offset_m, cfg.lateral_offset_m))

        object_y_gripper = np.array([np.cos(angle), np.sin(angle), 0.0])
        object_z_gripper = Rotation.from_rotvec(tilt * object_y_gripper).apply([0.0, 0.0, -1.0])
        object_x_gripper = np.cross(object_y_gripper, object_z_gripper)
        object_R_gripper = np.column_stack([object_x_gripper, object_y_gripper, object_z_gripper])

        # Height of the grasp centre along the object axis: low enough that the pads are on
        # the object, high enough that the object protrudes past the fingertips.
        tip_x = np.array([-1.0, 1.0]) * cfg.finger_width_m / 2
        corners = np.array([[x, 0.0, cfg.fingertip_z_m] for x in tip_x])
        finger_drop_m = (corners @ object_R_gripper.T)[:, 2].min()
        z_low = self.obj.tip_z_m + cfg.min_protrusion_m - finger_drop_m
        z_high = min(z_low + cfg.height_span_m, self.obj.mesh.bounds[1, 2] - cfg.pad_size_m[1] / 3)
        if z_high < z_low:
            return None
        center = np.array([0.0, 0.0, z_low + height_u * (z_high - z_low)])
        center += lateral * object_x_gripper

        gripper_T_object = make_pose(object_R_gripper.T, -object_R_gripper.T @ center)
        profiles = self._pad_profiles(gripper_T_object)
        if profiles is None:
            return None
        y_left, y_right = profiles
        left_m, right_m = y_left.min(), y_right.max()
        width_m = right_m - left_m
        gap_m = width_m - 2 * squeeze
        if gap_m > cfg.max_opening_m or gap_m < 1e-3:
            return None
        patch_left = np.count_nonzero(y_left <= left_m + squeeze) * self._cell_area_m2
        patch_right = np.count_nonzero(y_right >= right_m - squeeze) * self._cell_area_m2
        if min(patch_left, patch_right) < cfg.min_patch_area_m2:
            return None
        gripper_T_object[1, 3] -= 0.5 * (left_m + right_m)
        if not self._clears_fingers(gripper_T_object, gap_m):
            return None
        return Grasp(gripper_T_object, float(gap_m), squeeze, tilt, angle)

    def _pad_profiles(self, gripper_T_object: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Object surface y under each pad: first hits of rays cast along ±y, gripper frame.

        None where a pad's rays miss the object.
        """
        far = self.obj.mesh.extents.max() + 0.1
        n = len(self._pad_grid)
        origins = np.zeros((2 * n, 3))
        origins[:, [0, 2]] = np.vstack([self._pad_grid, self._pad_grid])
        origins[:n, 1], origins[n:, 1] = -far, far
        directions = np.zeros((2 * n, 3))
        directions[:n, 1], directions[n:, 1] = 1.0, -1.0
        object_T_gripper = np.linalg.inv(gripper_T_object)
        hits, ray_ids, _ = self.obj.mesh.ray.intersects_location(
            transform_points(object_T_gripper, origins),
            directions @ object_T_gripper[:3, :3].T,
            multiple_hits=False,
        )
        if len(hits) == 0:
            return None
        y_hits = transform_points(gripper_T_object, hits)[:, 1]
        left, right = y_hits[ray_ids < n], y_hits[ray_ids >= n]
        if len(left) == 0 or len(right) == 0:
            return None
        return left, right

    def _clears_fingers(self, gripper_T_object: np.ndarray, gap_m: float) -> bool:
        """True if no object point is inside a finger (behind its gel) or the palm."""
        cfg = self.config
        points = transform_points(gripper_T_object, self._surface_points)
        x, y, z = points.T
        in_footprint = (np.abs(x) <= cfg.finger_width_m / 2) & (z <= cfg.fingertip_z_m)
        behind_gel = np.abs(y) > gap_m / 2 + cfg.squeeze_range_m[1] + 5e-4
        if np.any(in_footprint & behind_gel & (z >= cfg.palm_z_m)):
            return False
        return not np.any(in_footprint & (z < cfg.palm_z_m))
