"""A trained Stable-Baselines3 policy as an evaluation policy: ``--policies ppo:PATH``.

The model sees what the env's agent sees (:func:`tacgraph_gym.envs.observation.estimate_observation`
of the latest estimate and tactile observation) and its action is decoded as the env decodes
it, with the env's default ``max_pokes`` and poke force threshold.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from gymnasium import spaces

from estimation.interface import Estimate, Observation, Scene
from policies.model_file import load_model
from tacgraph_gym.envs.observation import estimate_observation, float_observation_space
from tacgraph_gym.envs.peg_insertion import PegInsertionConfig, decode_action
from tacgraph_gym.sim.poke_catalogue import CANONICAL_POKES
from tacgraph_gym.sim.pokes import POKE_ACTION_DIM, Poke

__all__ = ["LearnedPolicy"]


class LearnedPolicy:
    """Acts with a saved SB3 model trained on ``TacGraph/PegInsertion-v0`` or its discrete twin.

    A model with ``Discrete(8)`` actions (the discrete env's: a canonical poke, or insert)
    picks among the canonical pokes it has not made this episode (each at most once, as the
    hindsight reference and expected-success choose); a continuous one is decoded as the env
    decodes it. It sees ``pokes_left`` of the evaluation's budget, clipped to the env's
    default ``max_pokes``.

    Args:
        algo: The SB3 algorithm that saved the model (``ppo``, ``sac``, ...).
        path: The model's ``.zip``.

    Raises:
        FileNotFoundError: If the file does not exist.
        ValueError: If the algorithm is unknown or the model does not fit the env's spaces.
    """

    def __init__(self, algo: str, path: str | os.PathLike):
        from policies.train import ALGORITHMS

        if algo not in ALGORITHMS or algo == "dqn":
            raise ValueError(
                f"--policies {algo}:PATH: algo must be one of ppo, a2c, sac, td3, ddpg"
            )
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no trained model at {path} (make one with tacgraph train)")
        self.name = f"{algo}:{path}"
        # The env defaults the model was trained with.
        self.max_pokes = PegInsertionConfig.max_pokes
        self.force_threshold_n = PegInsertionConfig.poke_force_threshold_n
        ours = float_observation_space(self.max_pokes)
        actions = (
            spaces.Box(-1.0, 1.0, (POKE_ACTION_DIM + 1,), np.float32),
            spaces.Discrete(len(CANONICAL_POKES) + 1),
        )
        # Nothing pickled in the file is run: the spaces are ours (policies.model_file).
        self._model = load_model(algo, path, ours, actions, device="cpu")
        self._discrete = isinstance(self._model.action_space, spaces.Discrete)
        if self._discrete and self._model.action_space.n != len(CANONICAL_POKES) + 1:
            raise ValueError(
                f"{path} has {self._model.action_space} actions, not the discrete env's"
            )
        self._budget = self.max_pokes
        # A model saved before an observation key was added (pokes_left) acts on the keys it
        # has: load_model checked that each is this version's.
        self._space = self._model.observation_space
        self._observation: Observation | None = None
        self._actor = DiscreteActor.of(self._model.policy) if self._discrete else None
        self._made: list[int] = []

    @property
    def actor(self) -> DiscreteActor | None:
        """The model's actor in numpy, or None (SB3's ``predict`` acts instead).

        A discrete model of linear, tanh and ReLU layers has one (:class:`DiscreteActor`).
        """
        return self._actor

    def reset(self, scene: Scene, rng: np.random.Generator, budget: int = 3) -> None:
        """Deterministic actions: nothing to draw; the model sees the budget's pokes left."""
        self._observation = None
        self._budget = budget
        self._made = []

    def observe(self, observation: Observation) -> None:
        """The latest tactile observation (the model reads the measured wrench and contact)."""
        self._observation = observation

    def next_poke(self, estimate: Estimate, pokes_done: int) -> Poke | None:
        """The model's poke for the latest estimate, or None (a commit, or ``max_pokes`` made).

        Raises:
            RuntimeError: Before :meth:`observe`.
        """
        if self._observation is None:
            raise RuntimeError(
                f"{self.name}: next_poke() before observe(); the evaluation calls it"
            )
        if pokes_done >= self._budget:
            return None
        pokes_left = self._budget - pokes_done
        observation = estimate_observation(
            estimate, self._observation, pokes_done, self._space, pokes_left
        )
        if self._actor is not None or self._discrete:
            index = self._discrete_action(observation)
            if index >= len(CANONICAL_POKES):
                return None
            self._made.append(index)
            return CANONICAL_POKES[index].poke
        action, _ = self._model.predict(observation, deterministic=True)
        action = np.clip(np.asarray(action, dtype=float).ravel(), -1.0, 1.0)
        return decode_action(action, self.force_threshold_n)

    def _discrete_action(self, observation: dict[str, np.ndarray]) -> int:
        """The largest logit's action among insert and the pokes not made yet."""
        if self._actor is not None:
            logits = self._actor.logits(observation)
        else:
            import torch

            tensors, _ = self._model.policy.obs_to_tensor(observation)
            with torch.no_grad():
                distribution = self._model.policy.get_distribution(tensors).distribution
            logits = distribution.logits.numpy()[0].astype(float)
        logits[self._made] = -np.inf
        return int(np.argmax(logits))


class DiscreteActor:
    """A discrete SB3 actor-critic's deterministic action, computed in numpy.

    SB3's ``predict`` spends about 1.5 ms a call on tensors and checks for a network of two
    small layers; the same arithmetic in numpy takes tens of microseconds. It covers
    ``MultiInputPolicy`` with Box inputs flattened and concatenated (SB3's
    ``CombinedExtractor``), then linear layers with Tanh or ReLU between them; :meth:`of`
    gives None for anything else.

    Args:
        keys: The observation keys in the extractor's order.
        layers: (weight (out, in), bias (out,), activation) of each layer, the action
            logits' last (activation None).
    """

    def __init__(self, keys: list[str], layers: list[tuple[np.ndarray, np.ndarray, str | None]]):
        self.keys = keys
        self.layers = layers

    @classmethod
    def of(cls, policy) -> DiscreteActor | None:
        """The numpy copy of an SB3 policy's actor, or None where it does not apply."""
        import torch
        from stable_baselines3.common.torch_layers import CombinedExtractor

        extractor = getattr(policy, "pi_features_extractor", policy.features_extractor)
        if not isinstance(extractor, CombinedExtractor) or not all(
            isinstance(module, torch.nn.Flatten) for module in extractor.extractors.values()
        ):
            return None
        layers: list[tuple[np.ndarray, np.ndarray, str | None]] = []
        modules = [*policy.mlp_extractor.policy_net, policy.action_net]
        for module in modules:
            if isinstance(module, torch.nn.Linear):
                weight = module.weight.detach().numpy().astype(np.float64)
                layers.append((weight, module.bias.detach().numpy().astype(np.float64), None))
            elif isinstance(module, torch.nn.Tanh | torch.nn.ReLU) and layers:
                kind = "tanh" if isinstance(module, torch.nn.Tanh) else "relu"
                layers[-1] = (*layers[-1][:2], kind)
            else:
                return None
        return cls(list(extractor.extractors), layers)

    def act(self, observation: dict[str, np.ndarray]) -> int:
        """The action of the largest logit for one observation (key -> array)."""
        return int(np.argmax(self.logits(observation)))

    def logits(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """(actions,) the action logits for one observation (key -> array)."""
        x = np.concatenate([np.ravel(observation[key]).astype(np.float64) for key in self.keys])
        for weight, bias, activation in self.layers:
            x = weight @ x + bias
            if activation == "tanh":
                x = np.tanh(x)
            elif activation == "relu":
                x = np.maximum(x, 0.0)
        return x
