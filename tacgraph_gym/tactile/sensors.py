"""Sensors that differ: a random calibration per simulated GelSight, fixed across its frames.

No two real GelSight sensors are alike: their LEDs differ in brightness and colour, their gels
in thickness and stiffness, their printed marker grids in place and pitch, their cameras in
pose and focus, vignetting and noise. :class:`SensorVariation` draws such a sensor as a
:class:`~tacgraph_gym.tactile.pad.GelPadConfig` around a nominal one, and a gripper's pair as
a :class:`SensorPair` (two pads and the gels' common stiffness, which sets the elastic grasp).

Every parameter moves by ``fraction * spread`` from its nominal value, with a sign and a
fraction drawn per parameter: the fraction uniformly from ``band``. ``band=(0, 1)`` is the
training range; ``(1, 1.5)`` lies just outside it (held-out sensors: every parameter farther
from nominal than any training sensor's); ``(0, 2)`` is twice the variation.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from estimation.config_checks import check_fields
from estimation.validate import check_generator
from tacgraph_gym.sim.grasp_spring import ElasticGraspConfig
from tacgraph_gym.tactile.pad import GelPadConfig

__all__ = ["HELD_OUT_BAND", "TRAINING_BAND", "SensorPair", "SensorVariation", "sensor_rng"]

#: The band of the training sensors, and of the held-out ones just outside it.
TRAINING_BAND = (0.0, 1.0)
HELD_OUT_BAND = (1.0, 1.5)
# Tags the sensors' own stream, apart from every other [seed, ...] generator of the project.
_SENSOR_STREAM = 0x5E4502


def sensor_rng(seed: int) -> np.random.Generator:
    """The generator that draws the sensor pair of grasp (or data set) ``seed``."""
    return np.random.default_rng([int(seed), _SENSOR_STREAM])


def _triple(values: np.ndarray) -> tuple[float, float, float]:
    return float(values[0]), float(values[1]), float(values[2])


class SensorPair(NamedTuple):
    """The two pads of one gripper and the stiffness of their gels.

    Attributes:
        left, right: Each pad's sensor.
        stiffness_scale: The gels' stiffness relative to nominal; the elastic grasp's
            stiffness scales with it (:meth:`grasp`).
    """

    left: GelPadConfig
    right: GelPadConfig
    stiffness_scale: float

    def grasp(self, nominal: ElasticGraspConfig | None = None) -> ElasticGraspConfig:
        """The elastic grasp of these gels: ``nominal``'s stiffness times the scale."""
        nominal = nominal or ElasticGraspConfig()
        s = self.stiffness_scale
        (kx, ky, kz), (rx, ry, rz) = nominal.stiffness_n_per_m, nominal.stiffness_nm_per_rad
        return dataclasses.replace(
            nominal,
            stiffness_n_per_m=(s * kx, s * ky, s * kz),
            stiffness_nm_per_rad=(s * rx, s * ry, s * rz),
        )


@dataclass(frozen=True)
class SensorVariation:
    """How far sensors spread around a nominal one (at ``band`` 1).

    Relative spreads are fractions of the nominal value.

    Attributes:
        led_intensity: Each LED's brightness, relative.
        led_colour: Each LED colour channel, relative (tints the LED).
        ambient: The gel's base colour, relative.
        gel_thickness_m: The gel's thickness, m.
        gel_stiffness: The gels' stiffness (the grasp's), relative.
        gel_blur_m: The elastomer's smoothing of the height map, m.
        marker_offset_px: The printed grid's shift, each axis, px.
        marker_spacing: The printed grid's pitch, relative.
        marker_jitter_px: The most each dot's own misplacement spreads (std), px.
        camera_offset_px: The camera's shift against the gel, each axis, px.
        camera_roll_rad: The camera's roll, rad.
        focus_blur_px: The most defocus (std of the blur), px.
        vignetting: The corners' darkening, absolute.
        read_noise: The read noise's std, levels (added to the nominal's).
        shot_noise: The most photon noise, variance per level of signal.
    """

    led_intensity: float = 0.15
    led_colour: float = 0.08
    ambient: float = 0.1
    gel_thickness_m: float = 0.0004
    gel_stiffness: float = 0.1
    gel_blur_m: float = 0.0001
    marker_offset_px: float = 2.0
    marker_spacing: float = 0.02
    marker_jitter_px: float = 0.4
    camera_offset_px: float = 1.5
    camera_roll_rad: float = 0.01
    focus_blur_px: float = 0.6
    vignetting: float = 0.1
    read_noise: float = 1.0
    shot_noise: float = 0.02

    def __post_init__(self) -> None:
        check_fields(self, non_negative=[f.name for f in dataclasses.fields(self)])

    def draw(
        self,
        rng: np.random.Generator,
        nominal: GelPadConfig | None = None,
        band: tuple[float, float] = TRAINING_BAND,
    ) -> GelPadConfig:
        """One sensor drawn around ``nominal`` (default ``GelPadConfig()``).

        Args:
            rng: Draws everything.
            nominal: The sensor the variation is about.
            band: (low, high) the fraction of each spread a parameter moves, 0 <= low <= high.

        Raises:
            ValueError: For a band out of order or negative, or a draw whose gel would reach
                the LEDs (a band too wide for this variation).
        """
        check_generator("rng", rng)
        low, high = (float(b) for b in band)
        if not (0.0 <= low <= high and np.isfinite(high)):
            raise ValueError(f"band must be finite (low, high) with 0 <= low <= high, got {band}")
        nominal = nominal or GelPadConfig()

        def move(spread: float, size: int | tuple[int, int] | None = None) -> np.ndarray:
            """Signed deviations: a fraction from the band times a random sign, times spread."""
            fraction = rng.uniform(low, high, size)
            sign = rng.choice((-1.0, 1.0), size)
            return np.asarray(spread * fraction * sign)

        def magnitude(spread: float) -> float:
            """A one-sided amount (a blur, a noise): the band's fraction of ``spread``."""
            return float(spread * rng.uniform(low, high))

        # Drawn in this order (a data set's sensors depend on it).
        intensity = 1.0 + move(self.led_intensity, 3)
        tint = 1.0 + move(self.led_colour, (3, 3))
        led_rgb = np.clip(np.asarray(nominal.led_rgb) * intensity[:, None] * tint, 0.0, 255.0)
        ambient = np.clip(np.asarray(nominal.ambient_rgb) * (1.0 + move(self.ambient, 3)), 0, 255)
        thickness = nominal.gel_thickness_m + move(self.gel_thickness_m)
        blur = max(nominal.blur_sigma_m + move(self.gel_blur_m), 0.0)
        marker_offset = move(self.marker_offset_px, 2)
        spacing = 1.0 + move(self.marker_spacing)
        jitter = magnitude(self.marker_jitter_px)
        seed = int(rng.integers(2**31))
        camera_offset = move(self.camera_offset_px, 2)
        roll = move(self.camera_roll_rad)
        focus = nominal.focus_blur_px + magnitude(self.focus_blur_px)
        vignetting = np.clip(nominal.vignetting + move(self.vignetting), 0.0, 0.9)
        read_noise = nominal.image_noise_std + magnitude(self.read_noise)
        shot_noise = nominal.shot_noise + magnitude(self.shot_noise)
        sensor = dataclasses.replace(
            nominal,
            led_rgb=tuple(_triple(row) for row in led_rgb),
            ambient_rgb=_triple(ambient),
            gel_thickness_m=float(thickness),
            blur_sigma_m=float(blur),
            marker_offset_px=(
                float(nominal.marker_offset_px[0] + marker_offset[0]),
                float(nominal.marker_offset_px[1] + marker_offset[1]),
            ),
            marker_spacing_scale=float(nominal.marker_spacing_scale * spacing),
            marker_jitter_px=jitter,
            marker_seed=seed,
            camera_offset_px=(
                float(nominal.camera_offset_px[0] + camera_offset[0]),
                float(nominal.camera_offset_px[1] + camera_offset[1]),
            ),
            camera_roll_rad=float(nominal.camera_roll_rad + roll),
            focus_blur_px=float(focus),
            vignetting=float(vignetting),
            image_noise_std=float(read_noise),
            shot_noise=float(shot_noise),
        )
        return sensor

    def draw_pair(
        self,
        rng: np.random.Generator,
        nominal: GelPadConfig | None = None,
        band: tuple[float, float] = TRAINING_BAND,
    ) -> SensorPair:
        """A gripper's two sensors and their gels' stiffness (see :meth:`draw`)."""
        left = self.draw(rng, nominal, band)
        right = self.draw(rng, nominal, band)
        low, high = band
        stiffness = 1.0 + self.gel_stiffness * rng.uniform(low, high) * rng.choice((-1.0, 1.0))
        return SensorPair(left, right, float(stiffness))
