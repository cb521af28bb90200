"""TacGraph-Gym: tactile peg insertion in PyBullet with the estimator in the loop.

The simulated world lives in :mod:`tacgraph_gym.sim.world`::

    from tacgraph_gym.sim.world import TactileWorld, WorldConfig
    from tacgraph_gym.sim.poke_catalogue import PAPER_POKES

Importing the package registers the Gymnasium envs listed in :data:`ENV_IDS` (the one side
effect at import that Gymnasium expects); they are loaded, with pybullet, only when made::

    import gymnasium as gym
    import tacgraph_gym

    env = gym.make("TacGraph/PegInsertion-v0", object="wrench")
"""

from gymnasium.envs.registration import register

__version__ = "0.2.0"

_ENTRY_POINTS = (
    ("TacGraph/PegInsertion-v0", "tacgraph_gym.envs.peg_insertion:PegInsertionEnv"),
    ("TacGraph/PegInsertionDiscrete-v0", "tacgraph_gym.envs.peg_insertion:PegInsertionDiscreteEnv"),
)

for _env_id, _entry_point in _ENTRY_POINTS:
    # The env enforces reset-before-step itself (a RuntimeError that also covers stepping
    # after the end), so Gymnasium's OrderEnforcing wrapper is left out.
    register(id=_env_id, entry_point=_entry_point, order_enforce=False)

#: Every env id this package registers.
ENV_IDS: tuple[str, ...] = tuple(env_id for env_id, _ in _ENTRY_POINTS)
