"""What the robot observes at one step, and the truth behind it: :class:`Frame`, :class:`Truth`.

Plain data, importing no simulator: :class:`~tacgraph_gym.sim.world.TactileWorld` makes them,
and a recording read back (:mod:`tacgraph_gym.envs.recording`) rebuilds them from arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tacgraph_gym.sim.pokes import Poke
from tacgraph_gym.tactile.pad import PadReading

__all__ = ["Frame", "Truth"]


@dataclass(frozen=True, eq=False)
class Truth:
    """Ground truth from the simulator at one frame.

    Attributes:
        gripper_T_object_rest: (4, 4) rest pose o_r.
        world_T_object: (4, 4) object pose o_t.
        in_hand_T: (4, 4) in-hand displacement δ_t, gripper frame: o_t = g_t · δ_t · o_r.
        contact_point_world: (3,) m summary contact point c_t, or None without contact.
        contact_force_world: (3,) N force on the object from the environment f_t, or None.
        grasp_wrench: (6,) [N, N·m] force then torque about the gripper origin, gripper frame,
            caused by the contact (what the pads transmit; zero without contact).
    """

    gripper_T_object_rest: np.ndarray
    world_T_object: np.ndarray
    in_hand_T: np.ndarray
    contact_point_world: np.ndarray | None
    contact_force_world: np.ndarray | None
    grasp_wrench: np.ndarray


@dataclass(frozen=True, eq=False)
class Frame:
    """What the robot observes at one step, and the truth behind it.

    Attributes:
        t: Step index: 0 after the grasp, then one per poke.
        world_T_gripper: (4, 4) gripper pose g_t (proprioception).
        left, right: The two pads' readings.
        vision_points_world: (N, 3) m camera cloud at t = 0 in the vision regime, else None.
        truth: Ground truth.
        poke: The poke that produced this frame (None at t = 0).
        travel_m: How far the gripper moved along the poke before stopping (0 at t = 0).
        gripper_gap_m: Distance between the two undeformed gels (the finger opening).
    """

    t: int
    world_T_gripper: np.ndarray
    left: PadReading
    right: PadReading
    vision_points_world: np.ndarray | None
    truth: Truth
    poke: Poke | None = None
    travel_m: float = 0.0
    gripper_gap_m: float = 0.0

    @property
    def in_contact(self) -> bool:
        """Whether the object touches the environment (or the fixture) at this frame."""
        return self.truth.contact_point_world is not None
