"""The external depth camera of the vision+tactile regime (a RealSense D435 at about 0.4 m).

PyBullet's CPU TinyRenderer draws the scene, fingers included, so the fingers occlude the
object as they do on the robot. The segmentation buffer stands in for the paper's Segment
Anything masks (eroded by a pixel, as a mask's boundary is unreliable), and the depth gets the
noise of a D435 at that range: Gaussian along the ray with a standard deviation growing as the
square of the depth, and random dropout.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pybullet as pb
from scipy.ndimage import binary_erosion

from estimation.config_checks import check_fields
from tacgraph_gym.sim.bullet import BulletSim

__all__ = ["CameraConfig", "deproject", "view_projection", "vision_point_cloud"]


@dataclass(frozen=True)
class CameraConfig:
    """An RGB-D camera looking at the held object. Lengths in m, angles in degrees.

    Attributes:
        distance_m: Distance from the camera to the object's centre.
        yaw_deg, pitch_deg: Viewing direction (PyBullet's convention: pitch < 0 looks down).
        fov_deg: Vertical field of view.
        resolution_px: (H, W).
        near_m: Near clipping plane.
        far_m: Far clipping plane.
        depth_noise_m: Depth noise standard deviation at ``distance_m`` (scales with depth²).
        dropout: Fraction of valid pixels that return no depth.
        max_points: The returned cloud is a random subset of at most this many points.
    """

    distance_m: float = 0.4
    yaw_deg: float = 35.0
    pitch_deg: float = -25.0
    fov_deg: float = 30.0
    resolution_px: tuple[int, int] = (240, 320)
    near_m: float = 0.05
    far_m: float = 2.0
    depth_noise_m: float = 0.0008
    dropout: float = 0.05
    max_points: int = 2000

    def __post_init__(self) -> None:
        check_fields(
            self,
            positive=("distance_m", "fov_deg", "resolution_px", "near_m", "far_m", "max_points"),
            non_negative=("depth_noise_m",),
            fractions=("dropout",),
        )
        if self.near_m >= self.far_m:
            raise ValueError(f"CameraConfig.near_m must be below far_m, got {self.near_m}")


def view_projection(
    config: CameraConfig, target_world_m: Sequence[float] | np.ndarray
) -> tuple[list[float], list[float]]:
    """PyBullet view and projection matrices for a camera looking at ``target_world_m``.

    Both are 16-element lists, column-major, as PyBullet takes them.
    """
    view = pb.computeViewMatrixFromYawPitchRoll(
        cameraTargetPosition=list(map(float, target_world_m)),
        distance=config.distance_m,
        yaw=config.yaw_deg,
        pitch=config.pitch_deg,
        roll=0.0,
        upAxisIndex=2,
    )
    height, width = config.resolution_px
    projection = pb.computeProjectionMatrixFOV(
        config.fov_deg, width / height, config.near_m, config.far_m
    )
    return view, projection


def deproject(
    depth_buffer: np.ndarray, view: Sequence[float], config: CameraConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Turns an (H, W) OpenGL depth buffer into (H, W, 3) world points and (H, W) depth, m."""
    height, width = depth_buffer.shape
    near, far = config.near_m, config.far_m
    depth_m = far * near / (far - (far - near) * depth_buffer)
    tan_v = np.tan(np.deg2rad(config.fov_deg) / 2)
    tan_h = tan_v * width / height
    u = (2 * (np.arange(width) + 0.5) / width - 1) * tan_h
    v = (1 - 2 * (np.arange(height) + 0.5) / height) * tan_v
    uu, vv = np.meshgrid(u, v)
    camera_points = np.stack([uu * depth_m, vv * depth_m, -depth_m, np.ones_like(depth_m)], -1)
    world_T_camera = np.linalg.inv(np.asarray(view, float).reshape(4, 4).T)
    return (camera_points @ world_T_camera.T)[..., :3], depth_m


def vision_point_cloud(
    sim: BulletSim,
    object_name: str,
    target_world_m: Sequence[float] | np.ndarray,
    config: CameraConfig,
    rng: np.random.Generator,
) -> np.ndarray:
    """A noisy, segmented, partial point cloud of the object, (N, 3) m, world frame.

    Args:
        sim: The simulator holding the scene.
        object_name: The body to segment.
        target_world_m: (3,) m, world frame, where the camera looks.
        config: The camera.
        rng: Draws the depth noise, the dropout and the subset.
    """
    view, projection = view_projection(config, target_world_m)
    height, width = config.resolution_px
    _, depth_buffer, seg = sim.camera_image(view, projection, width, height)
    mask = binary_erosion(seg == sim.body_id(object_name), iterations=1)
    points, depth_m = deproject(depth_buffer, view, config)
    camera_world = np.linalg.inv(np.asarray(view, float).reshape(4, 4).T)[:3, 3]
    points, depth_m = points[mask], depth_m[mask]
    keep = rng.random(len(points)) >= config.dropout
    points, depth_m = points[keep], depth_m[keep]
    rays = points - camera_world
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    sigma = config.depth_noise_m * (depth_m / config.distance_m) ** 2
    points = points + rays * (sigma * rng.standard_normal(len(points)))[:, None]
    if len(points) > config.max_points:
        points = points[np.sort(rng.choice(len(points), config.max_points, replace=False))]
    return points
