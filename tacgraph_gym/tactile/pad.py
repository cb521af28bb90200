"""GelSight-Mini-like tactile rendering of a grasped rigid object on two gel pads.

Frames (lengths in m):

* Gripper frame: origin midway between the two undeformed gel surfaces, at the centre of the
  pads' sensing area; +z is the approach direction (palm to fingertips), +y the closing axis
  from the left pad to the right pad, x = y x z. The left gel surface is the plane
  y = -gap_m / 2 (gel at y < -gap_m / 2), the right one y = +gap_m / 2.
* Pad frame (camera convention): z is the viewing direction from inside the sensor toward the
  object, x runs along image columns (+z of the gripper on both pads), y along image rows. The
  undeformed gel surface is the plane z = 0, the gel fills -gel_thickness_m < z < 0.
* Pixels: (u, v) = (column, row) in px, floats, with integer values at pixel centres, so pixel
  (row r, col c) is centred at (u, v) = (c, r) and at pad
  ((c + 0.5 - W / 2) * size_x / W, (r + 0.5 - H / 2) * size_y / H, 0).

Per pad the renderer casts one ray per pixel (and one per marker) from the back of the gel along
+z of the pad against the object; the indentation depth is how far the first hit lies below the
gel surface. The RGB image is shaded by photometric stereo from the (slightly blurred) depth map
with three coloured point LEDs at the border of the gel, behind its surface (so a flat membrane
pressed toward the camera sees them at a lower angle and darkens: the cue that makes the depth
of a flat press observable, as the near LEDs of a GelSight Mini do), markers are dark dots
that follow the object's in-hand displacement inside the contact patch.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import trimesh
from scipy import ndimage
from trimesh.ray import ray_triangle

from estimation.config_checks import check_fields
from estimation.geometry.se3 import (
    invert_pose,
    make_pose,
    pose_from_rotvec,
    pose_to_rotvec,
    rotate_vectors,
    transform_points,
)
from estimation.tactile.inputs import printed_grid_px
from estimation.validate import (
    check_choice,
    check_number,
    check_positive,
    check_positive_int,
    check_rigid_transform,
)

if TYPE_CHECKING:
    from trimesh.ray import ray_pyembree

__all__ = ["SIDES", "GelPadConfig", "PadReading", "PadRenderer", "with_pad_stream"]

#: The two pads, in the order they are rendered.
SIDES = ("left", "right")

# Columns are the pad axes (x, y, z) in gripper coordinates; see the module docstring.
_GRIPPER_R_PAD = {
    "left": np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]),
    "right": np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]),
}
# Rays whose direction is this close to parallel to the hit triangle are treated as misses.
_GRAZING_COS = 1e-9


@dataclass(frozen=True)
class GelPadConfig:
    """A GelSight-Mini-like pad. Lengths in metres, colours in uint8 levels (0-255).

    Attributes:
        size_m: (rows extent along pad y, cols extent along pad x) of the sensing area.
        resolution_px: (H, W) of the images; the native GelSight Mini is 240 x 320.
        gel_thickness_m: Elastomer thickness; indentation depth saturates at this value.
        marker_grid: (rows, cols) of markers, evenly spaced (with a half-pitch margin at a
            ``marker_spacing_scale`` of 1).
        contact_threshold_m: Depth above which a pixel is in contact (point cloud, patch).
        marker_fade_m: Marker motion decays as exp(-(d / marker_fade_m)^2) at a distance d
            outside the contact patch.
        marker_radius_m: Radius of the printed marker dots.
        image_noise_std: Standard deviation of the additive Gaussian image noise.
        ambient_rgb: Image colour with all LEDs off (the grey-blue base of the gel).
        led_rgb: Colour of each of the three LEDs (red, green, blue) at full intensity.
        led_azimuth_rad: In-plane direction, from the pad centre toward each LED, as an angle in
            the pad x-y plane from +x toward +y (so -pi/2 is the image top).
        led_elevation_rad: Elevation of each LED above the gel plane seen from the pad centre;
            low, as the LEDs shine in from the border of the gel.
        led_distance_m: In-plane distance from the pad centre to each LED (outside the sensing
            area). With ``led_elevation_rad`` it puts the LEDs
            ``led_distance_m * tan(led_elevation_rad)`` behind the undeformed gel surface, so
            the light reaches a membrane pressed ``d`` toward the camera at a lower angle: a
            flat press darkens by about ``d / that height`` (4.6 % at 0.25 mm).
        led_falloff_m: Length over which each LED's glow fades away from its border.
        led_floor: Fraction of each LED's intensity that reaches the far side of the pad.
        vignetting: Relative darkening at the image corners.
        blur_sigma_m: Standard deviation of the Gaussian that smooths the height map before
            shading (the elastomer rounds off sharp edges).
        marker_rgb: Colour of the marker dots.
        marker_opacity: How much a marker dot covers the gel behind it, in [0, 1].
        marker_offset_px: (du, dv) shift of the printed grid from its nominal place, px.
        marker_spacing_scale: The printed grid's pitch relative to that half-pitch margin's,
            about the image centre.
        marker_jitter_px: Standard deviation of each printed dot's own misplacement, px.
        marker_seed: Which print: seeds the dots' misplacements (a sensor keeps its own).
        camera_offset_px: (du, dv) how far the camera is shifted against the gel, px: pixel
            (u, v) sees the gel point that a nominal camera sees at (u + du, v + dv).
        camera_roll_rad: The camera's rotation about its axis against the gel, rad.
        focus_blur_px: Standard deviation of the defocus blur of the whole image, px.
        shot_noise: Photon noise: each level's variance grows by this much per level of
            signal (so noise std = sqrt(image_noise_std^2 + shot_noise * level)).
        frame_rate_hz: Frames the camera delivers a second (the sensor's datasheet figure;
            the renderer renders what it is asked, and a poke's stream has
            ``WorldConfig.pad_stream_frames`` images).
    """

    size_m: tuple[float, float] = (0.018, 0.024)
    resolution_px: tuple[int, int] = (120, 160)
    gel_thickness_m: float = 0.0045
    marker_grid: tuple[int, int] = (7, 9)
    contact_threshold_m: float = 5e-5
    marker_fade_m: float = 0.002
    marker_radius_m: float = 0.0004
    image_noise_std: float = 1.5
    ambient_rgb: tuple[float, float, float] = (55.0, 62.0, 82.0)
    led_rgb: tuple[tuple[float, float, float], ...] = (
        (160.0, 40.0, 30.0),
        (30.0, 140.0, 50.0),
        (35.0, 50.0, 165.0),
    )
    led_azimuth_rad: tuple[float, float, float] = (-np.pi / 2, 5 * np.pi / 6, np.pi / 6)
    led_elevation_rad: float = 0.35
    led_distance_m: float = 0.015
    led_falloff_m: float = 0.004
    led_floor: float = 0.55
    vignetting: float = 0.3
    blur_sigma_m: float = 0.0003
    marker_rgb: tuple[float, float, float] = (38.0, 38.0, 44.0)
    marker_opacity: float = 0.9
    marker_offset_px: tuple[float, float] = (0.0, 0.0)
    marker_spacing_scale: float = 1.0
    marker_jitter_px: float = 0.0
    marker_seed: int = 0
    camera_offset_px: tuple[float, float] = (0.0, 0.0)
    camera_roll_rad: float = 0.0
    focus_blur_px: float = 0.0
    shot_noise: float = 0.0
    frame_rate_hz: float = 25.0

    def __post_init__(self) -> None:
        check_fields(  # every field's type (estimation.config_checks), and these signs
            self,
            positive=("marker_spacing_scale", "frame_rate_hz"),
            non_negative=("marker_jitter_px", "focus_blur_px", "shot_noise", "marker_seed"),
            fractions=("marker_opacity",),
        )
        for name in ("marker_offset_px", "camera_offset_px"):
            if len(getattr(self, name)) != 2:
                raise ValueError(f"GelPadConfig.{name} must be a pair, got {getattr(self, name)}")
        for name in ("size_m", "resolution_px", "marker_grid"):
            if len(getattr(self, name)) != 2:
                raise ValueError(f"GelPadConfig.{name} must be a pair, got {getattr(self, name)}")
        for name in ("resolution_px", "marker_grid"):
            for count in getattr(self, name):
                check_positive_int(f"GelPadConfig.{name}", count)
        lengths = (
            "gel_thickness_m",
            "contact_threshold_m",
            "marker_fade_m",
            "marker_radius_m",
            "led_falloff_m",
            "led_elevation_rad",
            "led_distance_m",
        )
        for name, value in [("size_m", v) for v in self.size_m] + [
            (name, getattr(self, name)) for name in lengths
        ]:
            check_positive(f"GelPadConfig.{name}", value)
        if len(self.led_rgb) != 3 or len(self.led_azimuth_rad) != 3:
            raise ValueError("GelPadConfig needs exactly three LEDs (led_rgb, led_azimuth_rad)")
        led_height_m = self.led_distance_m * np.tan(self.led_elevation_rad)
        if not led_height_m > self.gel_thickness_m:
            raise ValueError(
                f"the LEDs sit led_distance_m * tan(led_elevation_rad) = {led_height_m:.4g} m "
                f"behind the gel surface, which must exceed gel_thickness_m = "
                f"{self.gel_thickness_m} m (a fully pressed membrane would pass them); raise "
                "led_distance_m or led_elevation_rad"
            )
        check_number("GelPadConfig.image_noise_std", self.image_noise_std, minimum=0.0)
        check_number("GelPadConfig.blur_sigma_m", self.blur_sigma_m, minimum=0.0)

    @classmethod
    def gelsight_mini(cls, **overrides: Any) -> GelPadConfig:
        """A pad with a GelSight Mini's published geometry; ``overrides`` set any field.

        The Mini's sensing area is 18.6 x 14.3 mm, imaged at 320 x 240 px and 25 frames a
        second; its gel is about 4 mm thick with a 7 x 9 marker grid. Lighting and noise
        keep this model's defaults. The shipped tactile models are trained for the default
        pad (120 x 160 px over 18 x 24 mm), so a Mini needs its own (``tacgraph
        train-tactile`` on data made with it).
        """
        fields: dict[str, Any] = {
            "size_m": (0.0143, 0.0186),
            "resolution_px": (240, 320),
            "gel_thickness_m": 0.004,
            "marker_grid": (7, 9),
            "frame_rate_hz": 25.0,
        }
        return cls(**{**fields, **overrides})

    @property
    def marker_radius_px(self) -> float:
        """The printed dots' radius in the image, px (at the finer pixel pitch)."""
        return self.marker_radius_m / min(self.pixel_pitch_m)

    @property
    def pixel_pitch_m(self) -> tuple[float, float]:
        """(along rows / pad y, along columns / pad x) size of one pixel, m."""
        return (
            self.size_m[0] / self.resolution_px[0],
            self.size_m[1] / self.resolution_px[1],
        )


@dataclass(frozen=True, eq=False)
class PadReading:
    """One pad's reading. Pixel coordinates are (u, v) = (column, row), in px, floats.

    Attributes:
        rgb: (H, W, 3) uint8 GelSight-like image.
        depth_m: (H, W) gel indentation, m, exactly 0 outside the contact patch.
        marker_rest_px: (M, 2) marker centres in the undisplaced grasp, px, row-major over the
            marker grid.
        marker_shift_px: (M, 2) displacement of each marker, px.
        points_gripper: (N, 3) tactile point cloud, gripper frame, m: the contact pixels
            (depth > contact_threshold_m) de-projected onto the object surface, row-major.
            Where the object reaches through the whole gel (depth saturated at
            gel_thickness_m) the point is on the back of the gel instead.
        gripper_T_pad: (4, 4) pose of the pad frame.
        stream_rgb: The (H, W, 3) uint8 images the pad streamed before this one during the
            poke, oldest first (see ``WorldConfig.pad_stream_frames``); empty by default.
    """

    rgb: np.ndarray
    depth_m: np.ndarray
    marker_rest_px: np.ndarray
    marker_shift_px: np.ndarray
    points_gripper: np.ndarray
    gripper_T_pad: np.ndarray
    stream_rgb: tuple[np.ndarray, ...] = ()


def _make_intersector(
    mesh: trimesh.Trimesh,
) -> ray_pyembree.RayMeshIntersector | ray_triangle.RayMeshIntersector:
    """Embree ray intersector for ``mesh``, or trimesh's pure-numpy one without embreex."""
    try:
        from trimesh.ray import ray_pyembree
    except ImportError:  # pragma: no cover - embreex is a dependency; this is the slow path
        return ray_triangle.RayMeshIntersector(mesh)
    return ray_pyembree.RayMeshIntersector(mesh)


class PadRenderer:
    """Renders both gel pads of a parallel-jaw gripper holding one rigid object.

    Everything that does not depend on the pose (ray grids in the pad frame, marker windows,
    the no-contact background, the lighting fields) is computed once here.

    Args:
        mesh: The object, in its own frame, m. Should be watertight.
        config: The pad model (of both pads, unless ``right`` is given).
        right: The right pad's own model, for two sensors that differ (e.g. drawn by
            :class:`tacgraph_gym.tactile.sensors.SensorVariation`); same resolution and
            marker grid as ``config``.

    Raises:
        ValueError: For an empty mesh, or a right pad of another resolution or grid.
    """

    def __init__(
        self,
        mesh: trimesh.Trimesh,
        config: GelPadConfig = GelPadConfig(),
        right: GelPadConfig | None = None,
        *,
        _shared: PadRenderer | None = None,
    ):
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ValueError("mesh must be a non-empty trimesh.Trimesh")
        if not isinstance(config, GelPadConfig):
            raise TypeError(f"config must be a GelPadConfig, got {type(config).__name__}")
        self.mesh = mesh
        self.config = config
        if _shared is None:
            self._intersector = _make_intersector(mesh)
            # float64 plane of every face, object frame: the exact hit point along a ray
            self._face_normals = np.asarray(mesh.face_normals, dtype=float)
            self._face_offsets = np.einsum("ij,ij->i", self._face_normals, mesh.triangles[:, 0, :])
        else:
            self._intersector = _shared._intersector
            self._face_normals, self._face_offsets = _shared._face_normals, _shared._face_offsets

        height, width = config.resolution_px
        self._pitch_m = np.array(config.pixel_pitch_m)  # (rows, cols)
        cols = np.arange(width, dtype=float)
        rows = np.arange(height, dtype=float)
        pad_x = (cols + 0.5 - width / 2) * self._pitch_m[1]
        pad_y = (rows + 0.5 - height / 2) * self._pitch_m[0]
        nominal_x, nominal_y = np.meshgrid(pad_x, pad_y)  # (H, W) each
        # Where each pixel looks on the gel: the nominal grid through the camera's pose.
        roll = config.camera_roll_rad
        self._camera_R = np.array([[np.cos(roll), -np.sin(roll)], [np.sin(roll), np.cos(roll)]])
        self._camera_offset_m = np.asarray(config.camera_offset_px, float) * self._pitch_m[::-1]
        pixel_xy = self._camera_to_pad(np.stack([nominal_x.ravel(), nominal_y.ravel()], axis=1))
        grid_x, grid_y = (pixel_xy[:, i].reshape(height, width) for i in range(2))

        # The printed dots, on the gel: the nominal grid offset, scaled and jittered.
        printed_px = printed_grid_px(
            config.resolution_px, config.marker_grid, config.marker_spacing_scale
        )
        if any(config.marker_offset_px):
            printed_px = printed_px + np.asarray(config.marker_offset_px, float)
        if config.marker_jitter_px > 0:
            jitter = np.random.default_rng([config.marker_seed, 24]).standard_normal(
                printed_px.shape
            )
            printed_px = printed_px + config.marker_jitter_px * jitter
        self._marker_pad_xy = self._px_to_pad_xy(printed_px)
        # ... and where the camera sees them at rest.
        self._marker_rest_px = self._pad_xy_to_px(self._pad_to_camera(self._marker_pad_xy))
        self._marker_pixel = (
            np.clip(np.rint(self._marker_rest_px[:, 1]).astype(int), 0, height - 1),
            np.clip(np.rint(self._marker_rest_px[:, 0]).astype(int), 0, width - 1),
        )

        # Rays in the pad frame: every pixel, then every marker, from the back of the gel.
        ray_xy = np.concatenate([pixel_xy, self._marker_pad_xy])
        self._pad_ray_origins = np.column_stack(
            [ray_xy, np.full(len(ray_xy), -config.gel_thickness_m)]
        )

        # Marker dots: a square window of pixel offsets around each (sub-pixel) centre.
        radius_px = config.marker_radius_m / self._pitch_m.min()
        half = int(np.ceil(radius_px + 1.0))
        offsets = np.arange(-half, half + 1)
        self._marker_radius_px = radius_px
        self._window_dv, self._window_du = (o.ravel() for o in np.meshgrid(offsets, offsets))

        self._build_lighting(grid_x, grid_y, nominal_x, nominal_y)

        self._right = self
        if right is not None and right != config:
            if not isinstance(right, GelPadConfig):
                raise TypeError(f"right must be a GelPadConfig, got {type(right).__name__}")
            for name in ("resolution_px", "marker_grid"):
                if getattr(right, name) != getattr(config, name):
                    raise ValueError(
                        f"the two pads must share {name}: left {getattr(config, name)}, right "
                        f"{getattr(right, name)}"
                    )
            self._right = PadRenderer(mesh, right, _shared=self)

    def _sensor(self, side: str) -> PadRenderer:
        """The renderer of one side's sensor (this one, or the right pad's own)."""
        return self if side == "left" else self._right

    # ----------------------------------------------------------------------------- geometry
    def _px_to_pad_xy(self, uv_px: np.ndarray) -> np.ndarray:
        """(N, 2) pixel (u, v) of the nominal camera to (N, 2) pad (x, y), m."""
        height, width = self.config.resolution_px
        return np.column_stack(
            [
                (uv_px[:, 0] + 0.5 - width / 2) * self._pitch_m[1],
                (uv_px[:, 1] + 0.5 - height / 2) * self._pitch_m[0],
            ]
        )

    def _pad_xy_to_px(self, xy_m: np.ndarray) -> np.ndarray:
        """(N, 2) pad (x, y), m, to (N, 2) pixel (u, v) of the nominal camera."""
        height, width = self.config.resolution_px
        return np.column_stack(
            [xy_m[:, 0] / self._pitch_m[1] + width / 2 - 0.5,
             xy_m[:, 1] / self._pitch_m[0] + height / 2 - 0.5]
        )  # fmt: skip

    def _camera_to_pad(self, xy_m: np.ndarray) -> np.ndarray:
        """(N, 2) nominal-camera positions to the gel's, m (the camera's pose applied)."""
        if self.config.camera_roll_rad == 0.0 and not self._camera_offset_m.any():
            return xy_m
        return xy_m @ self._camera_R.T + self._camera_offset_m

    def _pad_to_camera(self, xy_m: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`_camera_to_pad`."""
        if self.config.camera_roll_rad == 0.0 and not self._camera_offset_m.any():
            return xy_m
        return (xy_m - self._camera_offset_m) @ self._camera_R

    @staticmethod
    def gripper_T_pad(side: str, gap_m: float) -> np.ndarray:
        """The (4, 4) pose of one pad's camera frame in the gripper frame.

        Args:
            side: "left" (at y = -gap_m / 2, looking along +y) or "right" (at +gap_m / 2,
                looking along -y).
            gap_m: Distance between the two undeformed gel surfaces, m, > 0.

        Raises:
            ValueError: On an unknown side or a gap that is not finite and positive.
        """
        check_choice("side", side, SIDES)
        gap = check_positive("gap_m", gap_m)
        sign = -1.0 if side == "left" else 1.0
        return make_pose(_GRIPPER_R_PAD[side], [0.0, sign * gap / 2, 0.0])

    # ----------------------------------------------------------------------------- shading
    def _build_lighting(
        self,
        grid_x: np.ndarray,
        grid_y: np.ndarray,
        nominal_x: np.ndarray,
        nominal_y: np.ndarray,
    ) -> None:
        """Precomputes the LED positions, per-pixel LED intensities and the background.

        ``grid_x, grid_y`` are the (H, W) gel positions the pixels see (the LEDs belong to the
        gel's housing), ``nominal_x, nominal_y`` the nominal ones (the vignette is the lens's).
        """
        cfg = self.config
        azimuth = np.asarray(cfg.led_azimuth_rad, dtype=float)
        # LEDs at the border, on the camera side of the membrane (pad -z), pad frame.
        self._led_height_m = np.float32(cfg.led_distance_m * np.tan(cfg.led_elevation_rad))
        led_xy = cfg.led_distance_m * np.column_stack([np.cos(azimuth), np.sin(azimuth)])
        grid_xy = np.stack([grid_x, grid_y], axis=-1).astype(np.float32)  # (H, W, 2)
        # (H, W, 3 lights, 2) in-plane offset from each pixel toward each LED
        self._to_led_xy = (led_xy[None, None] - grid_xy[:, :, None]).astype(np.float32)
        # Cosine of incidence on the flat, undeformed membrane: what a pressed one is shaded
        # relative to, so the no-contact image is exactly the background.
        self._flat_shade = self._incidence(np.zeros(grid_x.shape, np.float32), 0.0, 0.0)

        # Each LED glows brightest at the border it sits on and fades across the pad.
        half_extent = np.array([cfg.size_m[1], cfg.size_m[0]]) / 2
        intensity = []
        for az in azimuth:
            toward = np.array([np.cos(az), np.sin(az)])
            reach = np.abs(toward) @ half_extent  # support of the pad rectangle along `toward`
            distance = reach - (grid_x * toward[0] + grid_y * toward[1])
            glow = np.exp(-distance / cfg.led_falloff_m)
            intensity.append(cfg.led_floor + (1.0 - cfg.led_floor) * glow)
        radius2 = (nominal_x / half_extent[0]) ** 2 + (nominal_y / half_extent[1]) ** 2
        vignette = 1.0 - cfg.vignetting * radius2 / 2.0  # corners have radius2 = 2
        # (H, W, 3 lights) intensity times vignette; (3 lights, 3 channels) colours
        self._led_field = (np.stack(intensity, axis=-1) * vignette[..., None]).astype(np.float32)
        self._led_rgb = np.asarray(cfg.led_rgb, dtype=np.float32)
        self._ambient_field = (vignette[..., None] * np.asarray(cfg.ambient_rgb)).astype(np.float32)
        self._background = self._ambient_field + self._led_field @ self._led_rgb
        self._blur_sigma_px = cfg.blur_sigma_m / self._pitch_m

    def _incidence(
        self, height_m: np.ndarray, slope_x: np.ndarray | float, slope_y: np.ndarray | float
    ) -> np.ndarray:
        """(H, W, 3 lights) cosine of incidence of each LED's light on the membrane.

        Args:
            height_m: (H, W) how far the membrane is pressed toward the camera, m.
            slope_x: (H, W) or scalar d height / d pad x.
            slope_y: (H, W) or scalar d height / d pad y.
        """
        # The membrane is at pad z = -height; its normal toward the camera is
        # (-dh/dx, -dh/dy, -1) / norm, so a pressed area's rim faces outward, into the lights.
        # The vector from the membrane to an LED: (to_led_xy, height - led_height).
        to_led = self._to_led_xy
        to_led_z = height_m[..., None] - self._led_height_m
        length = np.sqrt(to_led[..., 0] ** 2 + to_led[..., 1] ** 2 + to_led_z**2)
        slope_x = np.asarray(slope_x, np.float32)[..., None]
        slope_y = np.asarray(slope_y, np.float32)[..., None]
        inv_norm = 1.0 / np.sqrt(1.0 + slope_x**2 + slope_y**2)
        dot = -slope_x * to_led[..., 0] - slope_y * to_led[..., 1] - to_led_z
        return (dot * inv_norm / length).astype(np.float32)

    def background_rgb(self, side: str) -> np.ndarray:
        """The (H, W, 3) uint8 no-contact image of a pad, without noise or markers' motion.

        Each side's own sensor (the same one unless the renderer was given a ``right`` pad);
        markers are drawn at rest, the defocus applied, no noise: what a sensor's rest image
        averaged over many frames shows.
        """
        check_choice("side", side, SIDES)
        sensor = self._sensor(side)
        image = sensor._background.copy()
        sensor._draw_markers(image, sensor._marker_rest_px)
        image = sensor._defocus(image)
        return np.clip(np.rint(image), 0, 255).astype(np.uint8)

    def _defocus(self, image: np.ndarray) -> np.ndarray:
        """The (H, W, 3) float32 image blurred by the camera's defocus, if it has any."""
        sigma = self.config.focus_blur_px
        if sigma <= 0:
            return image
        return ndimage.gaussian_filter(image, (sigma, sigma, 0.0), mode="nearest", truncate=3.0)

    def _shade(self, depth_m: np.ndarray) -> np.ndarray:
        """(H, W, 3) float32 image of the gel under indentation ``depth_m`` (H, W), m."""
        if not np.any(depth_m):
            return self._background.copy()
        height = ndimage.gaussian_filter(
            depth_m.astype(np.float32), self._blur_sigma_px, mode="nearest", truncate=3.0
        )
        slope_y, slope_x = np.gradient(height, *self._pitch_m.astype(np.float32))
        if self.config.camera_roll_rad != 0.0:
            # The pixels' axes are the camera's; the LEDs' offsets are in the gel's. A gradient
            # turns with the positions (p_gel = R p_cam, so grad_gel = R grad_cam).
            rotation = self._camera_R.astype(np.float32)
            slope_x, slope_y = (
                rotation[0, 0] * slope_x + rotation[0, 1] * slope_y,
                rotation[1, 0] * slope_x + rotation[1, 1] * slope_y,
            )
        # Relative to the flat membrane, so the background is exactly the no-contact image.
        gain = np.maximum(self._incidence(height, slope_x, slope_y), 0.0) / self._flat_shade
        return self._ambient_field + (self._led_field * gain) @ self._led_rgb

    def _draw_markers(self, image: np.ndarray, centres_px: np.ndarray) -> None:
        """Blends anti-aliased dark dots at (M, 2) (u, v) ``centres_px`` into ``image``."""
        height, width = self.config.resolution_px
        base_u = np.floor(centres_px[:, 0]).astype(int)
        base_v = np.floor(centres_px[:, 1]).astype(int)
        cols = base_u[:, None] + self._window_du  # (M, K*K)
        rows = base_v[:, None] + self._window_dv
        distance = np.hypot(cols - centres_px[:, :1], rows - centres_px[:, 1:])
        coverage = np.clip(self._marker_radius_px + 0.5 - distance, 0.0, 1.0)
        inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height) & (coverage > 0)
        coverage_px = np.zeros(height * width, dtype=np.float32)
        np.maximum.at(coverage_px, rows[inside] * width + cols[inside], coverage[inside])
        alpha = (self.config.marker_opacity * coverage_px).reshape(height, width, 1)
        image *= 1.0 - alpha
        image += alpha * np.asarray(self.config.marker_rgb, dtype=np.float32)

    # ----------------------------------------------------------------------------- rendering
    def render(
        self,
        gripper_T_object: np.ndarray,
        in_hand_T: np.ndarray,
        gap_m: float,
        rng: np.random.Generator,
    ) -> tuple[PadReading, PadReading]:
        """Renders both pads.

        Args:
            gripper_T_object: (4, 4) pose of the object in the gripper frame (already including
                the in-hand displacement).
            in_hand_T: (4, 4) in-hand displacement since the rest grasp, gripper frame
                (gripper_T_object = in_hand_T @ gripper_T_object_rest); it moves the markers.
            gap_m: Distance between the two undeformed gel surfaces, m, > 0.
            rng: Source of the image noise (left pad drawn first, then right).

        Returns:
            The (left, right) readings.

        Raises:
            ValueError: If a pose is not a rigid transform or gap_m is not finite and > 0.
            TypeError: If rng is not a numpy Generator.
        """
        gripper_T_object = check_rigid_transform("gripper_T_object", gripper_T_object)
        in_hand_T = check_rigid_transform("in_hand_T", in_hand_T)
        gap = check_positive("gap_m", gap_m)
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        left = self._render_pad("left", gripper_T_object, in_hand_T, gap, rng)
        right = self._right._render_pad("right", gripper_T_object, in_hand_T, gap, rng)
        return left, right

    def _cast(self, pad_T_object: np.ndarray, first_ray: int = 0) -> np.ndarray:
        """Casts the pad rays from ``first_ray`` on against the object.

        Returns:
            (R,) indentation depth under each ray (pixels, then markers), m, in
            [0, gel_thickness_m].
        """
        object_T_pad = invert_pose(pad_T_object)
        pad_origins = self._pad_ray_origins[first_ray:]
        origins = transform_points(object_T_pad, pad_origins)
        direction = object_T_pad[:3, 2].copy()
        triangle = self._intersector.intersects_first(
            origins, np.broadcast_to(direction, origins.shape)
        )
        depth = np.zeros(len(origins))
        hit = np.flatnonzero(triangle >= 0)
        if hit.size == 0:
            return depth
        # Embree only says which face is hit (in float32); the hit itself comes from that
        # face's plane in the pad frame, n . p = offset, in float64.
        pad_n_face = rotate_vectors(pad_T_object, self._face_normals)
        pad_offset = self._face_offsets + pad_n_face @ pad_T_object[:3, 3]
        normal, offset = pad_n_face[triangle[hit]], pad_offset[triangle[hit]]
        cos = normal[:, 2]  # against the ray direction, +z of the pad
        entering = cos < -_GRAZING_COS
        xy = pad_origins[hit, :2]
        z_hit = (offset - normal[:, 0] * xy[:, 0] - normal[:, 1] * xy[:, 1]) / np.where(
            entering, cos, -1.0
        )
        thickness = self.config.gel_thickness_m
        # A ray whose first face is one it leaves through starts inside the object: the object
        # reaches through the whole gel and the depth saturates.
        leaving = cos > _GRAZING_COS
        depth[hit] = np.where(
            entering, np.clip(-z_hit, 0.0, thickness), np.where(leaving, thickness, 0.0)
        )
        return depth

    def _render_pad(
        self,
        side: str,
        gripper_T_object: np.ndarray,
        in_hand_T: np.ndarray,
        gap_m: float,
        rng: np.random.Generator,
    ) -> PadReading:
        cfg = self.config
        height, width = cfg.resolution_px
        n_pixels = height * width
        gripper_T_pad = self.gripper_T_pad(side, gap_m)
        depth_all = self._cast(invert_pose(gripper_T_pad) @ gripper_T_object)

        depth_m = depth_all[:n_pixels].reshape(height, width)
        contact = depth_m > cfg.contact_threshold_m
        # The hit points: each contact pixel's ray, depth_m below the gel surface.
        pad_p_contact = np.column_stack(
            [self._pad_ray_origins[:n_pixels][contact.ravel(), :2], -depth_m[contact]]
        )
        points_gripper = transform_points(gripper_T_pad, pad_p_contact)

        # Markers are printed on the gel, which sticks to the object: each follows the
        # material point it touched in the rest grasp, so cast the marker rays at rest.
        gripper_T_object_rest = invert_pose(in_hand_T) @ gripper_T_object
        marker_depth_rest_m = self._cast(
            invert_pose(gripper_T_pad) @ gripper_T_object_rest, first_ray=n_pixels
        )
        marker_shift_px = self._marker_shift(
            contact,
            depth_all[n_pixels:],
            marker_depth_rest_m,
            gripper_T_pad,
            in_hand_T,
        )
        image = self._shade(depth_m)
        self._draw_markers(image, self._marker_rest_px + marker_shift_px)
        image = self._defocus(image)
        if cfg.shot_noise > 0:
            noise = rng.standard_normal(image.shape, dtype=np.float32)
            variance = cfg.image_noise_std**2 + cfg.shot_noise * np.maximum(image, 0.0)
            image += np.sqrt(variance, dtype=np.float32) * noise
        elif cfg.image_noise_std > 0:
            noise = rng.standard_normal(image.shape, dtype=np.float32)
            image += np.float32(cfg.image_noise_std) * noise
        rgb = np.clip(np.rint(image), 0, 255).astype(np.uint8)
        return PadReading(
            rgb=rgb,
            depth_m=depth_m,
            marker_rest_px=self._marker_rest_px.copy(),
            marker_shift_px=marker_shift_px,
            points_gripper=points_gripper,
            gripper_T_pad=gripper_T_pad,
        )

    def _marker_shift(
        self,
        contact: np.ndarray,
        marker_depth_m: np.ndarray,
        marker_depth_rest_m: np.ndarray,
        gripper_T_pad: np.ndarray,
        in_hand_T: np.ndarray,
    ) -> np.ndarray:
        """(M, 2) marker displacement, px: the in-plane motion of the gel under each marker.

        Args:
            contact: (H, W) bool contact patch.
            marker_depth_m: (M,) indentation under each marker's centre now, m.
            marker_depth_rest_m: (M,) the same in the rest grasp, m.
            gripper_T_pad: (4, 4) pad pose.
            in_hand_T: (4, 4) in-hand displacement, gripper frame.
        """
        n_markers = len(self._marker_rest_px)
        if not contact.any():
            return np.zeros((n_markers, 2))
        in_contact = marker_depth_m > self.config.contact_threshold_m
        # The gel surface point under each marker in the rest grasp: on the object where it
        # touched, else the undeformed gel surface.
        pad_p_marker = np.column_stack([self._marker_pad_xy, -marker_depth_rest_m])
        gripper_p_marker = transform_points(gripper_T_pad, pad_p_marker)
        # in_hand_T p - p, written so that an identity displacement gives exactly zero.
        gripper_motion = gripper_p_marker @ (in_hand_T[:3, :3] - np.eye(3)).T + in_hand_T[:3, 3]
        pad_motion = rotate_vectors(invert_pose(gripper_T_pad), gripper_motion)
        image_motion = pad_motion[:, :2]
        if self.config.camera_roll_rad != 0.0:
            image_motion = image_motion @ self._camera_R  # into the camera's axes
        shift_px = image_motion / self._pitch_m[::-1]  # (x / col pitch, y / row pitch)

        distance_m = ndimage.distance_transform_edt(~contact, sampling=self._pitch_m)
        distance_m = distance_m[self._marker_pixel]
        weight = np.where(in_contact, 1.0, np.exp(-((distance_m / self.config.marker_fade_m) ** 2)))
        return shift_px * weight[:, None]


def with_pad_stream(
    renderer: PadRenderer,
    left: PadReading,
    right: PadReading,
    in_hand_T: np.ndarray,
    gripper_T_object_rest: np.ndarray,
    gap_m: float,
    frames: int,
    rng: np.random.Generator,
) -> tuple[PadReading, PadReading]:
    """The two readings with the ``frames - 1`` images a camera streamed before them.

    The stream follows the in-hand motion from rest to ``in_hand_T`` in equal steps of its
    rotation vector and translation; the readings themselves are the last frame.

    Args:
        renderer: The pads' renderer.
        left: The observed left reading.
        right: The observed right reading.
        in_hand_T: (4, 4) their in-hand displacement δ, gripper frame.
        gripper_T_object_rest: (4, 4) the rest pose o_r.
        gap_m: The gel gap, m.
        frames: Frames in all, the observed one included (1: no stream).
        rng: The streamed images' noise.
    """
    rotvec, translation = pose_to_rotvec(in_hand_T)
    streams: tuple[list[np.ndarray], list[np.ndarray]] = ([], [])
    for k in range(1, int(frames)):
        fraction = k / frames
        partial_T = pose_from_rotvec(fraction * rotvec, fraction * translation)
        readings = renderer.render(partial_T @ gripper_T_object_rest, partial_T, gap_m, rng)
        for stream, reading in zip(streams, readings, strict=True):
            stream.append(reading.rgb)
    return replace(left, stream_rgb=tuple(streams[0])), replace(right, stream_rgb=tuple(streams[1]))
