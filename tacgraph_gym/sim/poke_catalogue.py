"""Every named set of pokes: the paper's, the discrete env's actions, info-gain's candidates.

All are in the world frame of the built-in environment (the plate and step of
:mod:`tacgraph_gym.sim.environment`), with targets inside its poke region.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from tacgraph_gym.sim.pokes import Poke

__all__ = ["CANDIDATE_POKES", "CANONICAL_POKES", "PAPER_POKES", "NamedPoke"]

#: The paper's protocol: three angled pokes into the environment, each made to touch at one
#: place (the paper's single-contact assumption): the tip onto the plate in front of the
#: step's wall, leaning away from it; onto the step's top near its edge, leaning toward +x;
#: and onto the step's top from the side, leaning toward +y.
PAPER_POKES: tuple[Poke, ...] = (
    Poke(tilt_rad=float(np.deg2rad(20.0)), azimuth_rad=float(np.pi), target_xy_m=(-0.015, 0.0)),
    Poke(tilt_rad=float(np.deg2rad(25.0)), azimuth_rad=0.0, target_xy_m=(0.025, -0.012)),
    Poke(tilt_rad=float(np.deg2rad(20.0)), azimuth_rad=float(np.pi / 2), target_xy_m=(0.02, 0.01)),
)


class NamedPoke(NamedTuple):
    """A fixed poke of the discrete action set, with a name for tables and logs."""

    name: str
    poke: Poke


_DEG = math.pi / 180.0
#: The discrete env's pokes (built-in environment; world frame, m): the paper's three, then a
#: vertical poke onto the plate and one onto the step's top, one onto the step's top from -y,
#: and one onto the plate leaning away from the step's corner. Each touched with one contact
#: on every object over three grasps.
CANONICAL_POKES: tuple[NamedPoke, ...] = (
    NamedPoke("paper_plate_front_of_wall", PAPER_POKES[0]),
    NamedPoke("paper_step_top_edge", PAPER_POKES[1]),
    NamedPoke("paper_step_top_side", PAPER_POKES[2]),
    NamedPoke("plate_vertical", Poke(tilt_rad=0.0, azimuth_rad=0.0, target_xy_m=(-0.02, 0.0))),
    NamedPoke("step_top_vertical", Poke(tilt_rad=0.0, azimuth_rad=0.0, target_xy_m=(0.02, 0.0))),
    NamedPoke(
        "step_top_minus_y",
        Poke(tilt_rad=20 * _DEG, azimuth_rad=-math.pi / 2, target_xy_m=(0.02, -0.01)),
    ),
    NamedPoke(
        "plate_diagonal",
        Poke(tilt_rad=25 * _DEG, azimuth_rad=-3 * math.pi / 4, target_xy_m=(-0.02, -0.02)),
    ),
)


def _grid_pokes() -> tuple[Poke, ...]:
    """The info-gain grid of pokes, world frame, built-in environment.

    Tilts of 15 and 30 deg onto the plate 15 mm in front of the step's wall, leaning away
    from it (azimuth 180 deg), and onto the step's top 15 mm behind the wall, toward +x, +y,
    -x and -y.

    None on the plate leans toward the wall or along it (azimuth 0 and ±90 deg): there an
    object can touch the plate and the wall at once, which breaks the estimator's one-contact
    model.
    """
    plate = ((-0.015, 0.0), (math.pi,))
    step = ((0.015, 0.0), (0.0, math.pi / 2, math.pi, -math.pi / 2))
    return tuple(
        Poke(tilt_rad=math.radians(tilt_deg), azimuth_rad=azimuth, target_xy_m=target)
        for target, azimuths in (plate, step)
        for tilt_deg in (15.0, 30.0)
        for azimuth in azimuths
    )


#: The default candidates (world frame, the built-in environment's poke region): the
#: discrete env's seven canonical pokes (the paper's three first), then a grid of 10.
CANDIDATE_POKES: tuple[Poke, ...] = tuple(named.poke for named in CANONICAL_POKES) + _grid_pokes()
