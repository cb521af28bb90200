"""TacGraph-Gym: tactile peg insertion in PyBullet with the estimator in the loop.

The simulated world lives in :mod:`tacgraph_gym.world`::

    from tacgraph_gym.world import TactileWorld, WorldConfig, PAPER_POKES
"""

__version__ = "0.1.0"
