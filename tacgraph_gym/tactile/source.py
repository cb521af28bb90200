"""Tactile sources: what turns a simulated frame into the estimator's tactile inputs.

A tactile source turns a :class:`~tacgraph_gym.sim.world.Frame` into ``(P^T, δ_t, w_t, b_t)``,
an :class:`estimation.interface.Observation`. Two are interchangeable, by name:

- ``oracle`` (:mod:`tacgraph_gym.tactile.oracle`): the simulator's ground truth with
  configurable Gaussian noise;
- ``learned`` (:mod:`tacgraph_gym.tactile.learned`): the paper's neural depth, displacement
  and wrench models run on the simulated pad images.

Proprioception (the gripper pose and opening) and the external camera's cloud are passed
through as the world gives them: they are not tactile.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from estimation.interface import Observation
from estimation.lazy import import_object
from estimation.tactile import shipped_weights_present
from estimation.validate import check_choice
from tacgraph_gym.sim.frame import Frame

__all__ = [
    "TACTILE_SOURCES",
    "TactileSource",
    "check_frame",
    "default_tactile_source",
    "frame_observation",
    "make_tactile_source",
    "subsample_rows",
]


class TactileSource(Protocol):
    """Anything that turns a frame into an observation, drawing noise only from ``rng``."""

    name: str

    def observe(self, frame: Frame, rng: np.random.Generator) -> Observation:
        """The estimator's inputs for one frame."""
        ...


#: Tactile sources by name, as ``"module:Class"`` (imported on first use, so the learned
#: source's torch is only needed when asked for).
TACTILE_SOURCES: dict[str, str] = {
    "oracle": "tacgraph_gym.tactile.oracle:OracleTactileSource",
    "learned": "tacgraph_gym.tactile.learned:LearnedTactileSource",
}


def check_frame(frame: Any) -> Frame:
    """Returns ``frame`` if it is a world's :class:`~tacgraph_gym.sim.world.Frame`.

    Raises:
        TypeError: For anything else, naming what was given.
    """
    if not isinstance(frame, Frame):
        raise TypeError(
            f"frame must be a tacgraph_gym.sim.world.Frame (from TactileWorld.reset or poke), "
            f"got {type(frame).__name__}"
        )
    return frame


def default_tactile_source() -> str:
    """The default tactile source of the env, the evaluation and the CLI.

    ``"learned"`` where the trained models are present (the shipped weights), else
    ``"oracle"``.
    """
    return "learned" if shipped_weights_present() else "oracle"


def make_tactile_source(name: str, **kwargs: Any) -> TactileSource:
    """Builds the tactile source called ``name`` (see :data:`TACTILE_SOURCES`).

    Raises:
        ValueError: For an unknown name; the message lists the known ones.
    """
    check_choice("tactile source", name, TACTILE_SOURCES)
    return import_object(TACTILE_SOURCES[name])(**kwargs)


def frame_observation(
    frame: Frame,
    pad_points: list[np.ndarray],
    in_hand_T: np.ndarray,
    grasp_wrench: np.ndarray,
    in_contact: bool,
) -> Observation:
    """The estimator's input at ``frame``, from what a tactile source measured.

    Args:
        frame: The frame, for what the robot knows itself (gripper pose and gap, the
            camera's cloud).
        pad_points: Each pad's (N, 3) m cloud, gripper frame.
        in_hand_T: (4, 4) the measured in-hand displacement δ_t, gripper frame.
        grasp_wrench: (6,) [N, N·m] the measured grasp wrench w_t, gripper frame.
        in_contact: The detected contact b_t.
    """
    return Observation(
        world_T_gripper=frame.world_T_gripper.copy(),
        points_gripper=np.concatenate(pad_points, axis=0),
        in_hand_T=in_hand_T,
        grasp_wrench=grasp_wrench,
        in_contact=bool(in_contact),
        gripper_gap_m=float(frame.gripper_gap_m),
        vision_points_world=frame.vision_points_world,
    )


def subsample_rows(points: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """At most ``count`` rows of ``points``, drawn uniformly without replacement, in order.

    Every tactile source subsamples a pad's cloud this way.
    """
    if len(points) <= count:
        return points
    return points[np.sort(rng.choice(len(points), size=count, replace=False))]
