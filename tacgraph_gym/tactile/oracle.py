"""The ``oracle`` tactile source: the simulator's ground truth with Gaussian noise.

It is fast, and it isolates the estimator from the tactile models; its default noise is about
as large as the shipped learned models' errors on objects they never saw, so that oracle
results predict learned ones.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from scipy.spatial.transform import Rotation

from estimation.config_checks import check_fields
from estimation.interface import Observation
from estimation.validate import check_generator, check_int, check_number
from tacgraph_gym.sim.frame import Frame
from tacgraph_gym.tactile.source import check_frame, frame_observation, subsample_rows

__all__ = ["OracleNoiseConfig", "OracleTactileSource"]


@dataclass(frozen=True)
class OracleNoiseConfig:
    """Noise of the ``oracle`` tactile source. SI units; every sigma is one standard deviation.

    The defaults are the shipped learned models' mean errors on the test objects, turned into
    per-axis sigmas (a 3-D Gaussian's mean norm is 1.60 σ, a point's distance to the surface
    0.80 σ). The learned errors are not isotropic (the force error lies mostly along the
    closing axis), so these are a summary, not a model. All zeros (and a large
    ``max_points_per_pad``) gives the ground truth itself.

    Attributes:
        points_sigma_m: Isotropic Gaussian noise added to each tactile point, per axis.
        max_points_per_pad: Each pad's contact points are subsampled to at most this many
            (uniformly, without replacement); a 120 x 160 pad gives ~10^4.
        displacement_sigma_m: Noise on the translation of the in-hand displacement δ_t, per
            axis, gripper frame.
        displacement_sigma_rad: Noise on the rotation of δ_t: a rotation vector with this
            standard deviation per axis, gripper frame (0.0035 rad is about 0.2°).
        force_sigma_n: Noise on the grasp wrench's force, per axis, gripper frame.
        torque_sigma_nm: Noise on the grasp wrench's torque, per axis, gripper frame.
        contact_threshold_n: Contact is detected (b_t) when the *measured* force's norm is
            above this, as the paper detects contact from the wrench.
    """

    points_sigma_m: float = 4.4e-5
    max_points_per_pad: int = 800
    displacement_sigma_m: float = 5.7e-5
    displacement_sigma_rad: float = 0.0038
    force_sigma_n: float = 0.14
    torque_sigma_nm: float = 0.0036
    contact_threshold_n: float = 0.5

    def __post_init__(self) -> None:
        check_fields(self)  # every field's type (estimation.config_checks)
        for item in fields(self):
            name = f"OracleNoiseConfig.{item.name}"
            if item.name == "max_points_per_pad":
                check_int(name, self.max_points_per_pad, minimum=1)
            else:
                check_number(name, getattr(self, item.name), minimum=0.0)


class OracleTactileSource:
    """Ground truth turned into estimator inputs, with the noise of :class:`OracleNoiseConfig`.

    At every step:

    - ``points_gripper``: both pads' ``points_gripper`` (left then right), each subsampled to
      ``max_points_per_pad`` and perturbed by ``points_sigma_m``; given at every step,
      although estimators use them at t = 0 only.
    - ``in_hand_T``: ``truth.in_hand_T`` with its rotation perturbed on the left by a random
      rotation vector (``displacement_sigma_rad``) and its translation by
      ``displacement_sigma_m``, both in the gripper frame.
    - ``grasp_wrench``: ``truth.grasp_wrench`` plus noise (force, then torque).
    - ``in_contact``: the noisy force's norm above ``contact_threshold_n``.
    - ``world_T_gripper``, ``gripper_gap_m`` (proprioception) and ``vision_points_world``
      (the camera) are the frame's own, exactly.

    The rest grasp (``frame.t == 0``) is the reference of the tactile models: the
    displacement and the wrench are measured relative to the rest images, so at t = 0 they
    are exactly the identity and zero, and ``in_contact`` is False, whatever the noise. (A
    zero wrench plus noise could pass the threshold, and the t = 0 observation must show no
    contact.) Only the points are noisy at t = 0.

    The generator is consumed in a fixed order that does not depend on the sigmas (standard
    normals scaled by them; displacement and wrench before the points), so changing one
    sigma never changes the other noises' draws.

    Args:
        config: The noise levels.

    Raises:
        TypeError: If ``config`` is not an :class:`OracleNoiseConfig`.
    """

    name = "oracle"

    def __init__(self, config: OracleNoiseConfig = OracleNoiseConfig()):
        if not isinstance(config, OracleNoiseConfig):
            raise TypeError(f"config must be an OracleNoiseConfig, got {type(config).__name__}")
        self.config = config

    def observe(self, frame: Frame, rng: np.random.Generator) -> Observation:
        """The estimator's inputs for one frame.

        Args:
            frame: A frame from :class:`~tacgraph_gym.sim.world.TactileWorld`.
            rng: The only source of noise.

        Returns:
            The observation; see the class docstring for what is noisy.
        """
        check_generator("rng", rng)
        check_frame(frame)
        cfg = self.config
        truth = frame.truth
        if frame.t == 0:
            in_hand_T = np.eye(4)
            grasp_wrench = np.zeros(6)
            in_contact = False
        else:
            # δ' = [R_n R, t + t_n]: rotation noise about the gripper axes, translation
            # noise on δ's own translation (both gripper frame).
            rotvec_rad = cfg.displacement_sigma_rad * rng.standard_normal(3)
            shift_m = cfg.displacement_sigma_m * rng.standard_normal(3)
            in_hand_T = np.array(truth.in_hand_T, dtype=float)
            in_hand_T[:3, :3] = Rotation.from_rotvec(rotvec_rad).as_matrix() @ in_hand_T[:3, :3]
            in_hand_T[:3, 3] += shift_m
            sigmas = np.repeat([cfg.force_sigma_n, cfg.torque_sigma_nm], 3)
            grasp_wrench = truth.grasp_wrench + sigmas * rng.standard_normal(6)
            in_contact = bool(np.linalg.norm(grasp_wrench[:3]) > cfg.contact_threshold_n)
        points = [self._pad_points(pad.points_gripper, rng) for pad in (frame.left, frame.right)]
        return frame_observation(frame, points, in_hand_T, grasp_wrench, in_contact)

    def _pad_points(self, points_gripper: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One pad's (N, 3) m cloud, gripper frame: a random subset plus noise."""
        cfg = self.config
        points = np.asarray(points_gripper, dtype=float).reshape(-1, 3)
        points = subsample_rows(points, cfg.max_points_per_pad, rng)
        return points + cfg.points_sigma_m * rng.standard_normal(points.shape)
