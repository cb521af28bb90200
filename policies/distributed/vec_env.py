"""Stable-Baselines3's vector env with each environment in a Ray actor.

:class:`RayVecEnv` is SB3's ``SubprocVecEnv`` with Ray actors in place of processes: the same
environment functions, the same seeds and the same auto-reset, so its rollouts are those of the
local vector env, step for step, wherever the actors run (one CPU each, on a local instance or a
cluster, :func:`~policies.distributed.ray_runtime.ray_session`). ``make_vec_env(...,
vec_env_cls=RayVecEnv)`` builds one.

Each actor takes one CPU; a cluster with fewer CPUs than envs is refused at once. An actor that
dies (its worker killed, its node lost) is started again from the same environment function.
Dead before a ``reset``, it is reset as asked; dead during an episode, it is reset with a seed
drawn from its first seed and the restart count, so a run that loses an actor stays
repeatable. The episode it was in ends there: that step returns
``done`` with ``TimeLimit.truncated`` (the episode was cut short, not ended by the task), the last
observation as ``terminal_observation``, zero reward and ``"env_restarted": True`` in its info.
After ``max_restarts`` restarts of one env, RuntimeError.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import (
    VecEnv,
    VecEnvIndices,
    VecEnvObs,
    VecEnvStepReturn,
)
from stable_baselines3.common.vec_env.patch_gym import _patch_env
from stable_baselines3.common.vec_env.subproc_vec_env import _stack_obs

from policies.distributed.ray_runtime import import_ray

__all__ = ["RayVecEnv"]


class _EnvActor:
    """One environment inside a Ray actor, stepped as ``SubprocVecEnv``'s worker steps it."""

    def __init__(self, env_fn: Callable[[], gym.Env]):
        self.env = _patch_env(env_fn())

    def spaces(self) -> tuple[gym.Space, gym.Space, str | None]:
        return self.env.observation_space, self.env.action_space, self.env.render_mode

    def step(self, action: Any) -> tuple[Any, Any, bool, dict, dict]:
        observation, reward, terminated, truncated, info = self.env.step(action)
        done = terminated or truncated
        info["TimeLimit.truncated"] = truncated and not terminated
        reset_info: dict = {}
        if done:
            info["terminal_observation"] = observation
            observation, reset_info = self.env.reset()
        return observation, reward, done, info, reset_info

    def reset(self, seed: int | None, options: dict | None) -> tuple[Any, dict]:
        return self.env.reset(seed=seed, **({"options": options} if options else {}))

    def render(self) -> Any:
        return self.env.render()

    def get_attr(self, name: str) -> Any:
        return self.env.get_wrapper_attr(name)

    def has_attr(self, name: str) -> bool:
        try:
            self.env.get_wrapper_attr(name)
        except AttributeError:
            return False
        return True

    def set_attr(self, name: str, value: Any) -> None:
        setattr(self.env, name, value)

    def env_method(self, name: str, args: tuple, kwargs: dict) -> Any:
        return self.env.get_wrapper_attr(name)(*args, **kwargs)

    def is_wrapped(self, wrapper_class: type[gym.Wrapper]) -> bool:
        from stable_baselines3.common.env_util import is_wrapped

        return is_wrapped(self.env, wrapper_class)

    def close(self) -> None:
        self.env.close()


class RayVecEnv(VecEnv):
    """A vector env whose environments live in Ray actors (see the module docstring).

    Ray must be initialised first (:func:`~policies.distributed.ray_runtime.ray_session`).

    Args:
        env_fns: One function per environment that builds it (as ``SubprocVecEnv`` takes).
        max_restarts: Restarts allowed per environment before a failure is raised.

    Raises:
        RuntimeError: Without Ray, or when Ray is not initialised.
    """

    def __init__(self, env_fns: list[Callable[[], gym.Env]], max_restarts: int = 3):
        self._ray = import_ray()
        if not self._ray.is_initialized():
            raise RuntimeError("RayVecEnv needs Ray initialised (policies.distributed.ray_runtime)")
        cpus = self._ray.cluster_resources().get("CPU", 0)
        if cpus < len(env_fns):
            # Each actor takes a CPU: the ones that find none would wait for ever.
            raise RuntimeError(
                f"{len(env_fns)} envs need {len(env_fns)} CPUs of the Ray cluster, which has "
                f"{cpus:g}: use fewer envs (--n-envs) or a larger cluster"
            )
        self._actor_class = self._ray.remote(num_cpus=1)(_EnvActor)
        self._env_fns = list(env_fns)
        self._actors = [self._actor_class.remote(fn) for fn in self._env_fns]
        self.max_restarts = max_restarts
        self.restarts = [0] * len(env_fns)
        self._first_seeds: list[int | None] = [None] * len(env_fns)
        self._last_obs: list[Any] = [None] * len(env_fns)
        self._pending: list[Any] = []
        self.closed = False
        observation_space, action_space, render_mode = self._ray.get(
            self._actors[0].spaces.remote()
        )
        super().__init__(len(env_fns), observation_space, action_space)
        self.render_mode = render_mode

    # ------------------------------------------------------------------------ stepping
    def step_async(self, actions: np.ndarray) -> None:
        """Sends each env its action."""
        self._pending = [
            actor.step.remote(action) for actor, action in zip(self._actors, actions, strict=True)
        ]

    def step_wait(self) -> VecEnvStepReturn:
        """Each env's step; an env whose actor died is restarted (see the module docstring)."""
        from ray.exceptions import RayActorError

        results = []
        for index, ref in enumerate(self._pending):
            try:
                results.append(self._ray.get(ref))
            except RayActorError as error:
                results.append(self._restart(index, error))
        self._pending = []
        observations, rewards, dones, infos, reset_infos = zip(*results, strict=True)
        self.reset_infos = list(reset_infos)
        self._last_obs = list(observations)
        return (
            _stack_obs(observations, self.observation_space),
            np.stack(rewards),
            np.stack(dones),
            infos,
        )  # type: ignore[return-value]

    def reset(self) -> VecEnvObs:
        """Resets every env with the seeds and options set by ``seed``/``set_options``."""
        seeds = list(self._seeds)
        for index, seed in enumerate(seeds):
            if seed is not None and self._first_seeds[index] is None:
                self._first_seeds[index] = int(seed)
        from ray.exceptions import RayActorError

        refs = [
            actor.reset.remote(seed, options)
            for actor, seed, options in zip(self._actors, seeds, self._options, strict=True)
        ]
        results = []
        for index, ref in enumerate(refs):
            try:
                results.append(self._ray.get(ref))
            except RayActorError as error:  # died before its episode began: start it again
                self._replace_actor(index, error)
                actor = self._actors[index]
                results.append(
                    self._ray.get(actor.reset.remote(seeds[index], self._options[index]))
                )
        observations, reset_infos = zip(*results, strict=True)
        self.reset_infos = list(reset_infos)
        self._last_obs = list(observations)
        self._reset_seeds()
        self._reset_options()
        return _stack_obs(observations, self.observation_space)

    def _restart(self, index: int, error: Exception) -> tuple[Any, float, bool, dict, dict]:
        """A new actor for env ``index``, reset; the step that failed, as a cut-short episode."""
        self._replace_actor(index, error)
        first = self._first_seeds[index]
        seed = None
        if first is not None:
            seed = int(np.random.SeedSequence([first, self.restarts[index]]).generate_state(1)[0])
        observation, reset_info = self._ray.get(self._actors[index].reset.remote(seed, None))
        info = {
            "TimeLimit.truncated": True,
            "terminal_observation": self._last_obs[index],
            "env_restarted": True,
        }
        return observation, 0.0, True, info, reset_info

    def _replace_actor(self, index: int, error: Exception) -> None:
        """A new actor for env ``index``, built by its env function; counts the restart."""
        if self.restarts[index] >= self.max_restarts:
            raise RuntimeError(
                f"env {index}'s Ray actor died {self.restarts[index] + 1} times (max_restarts "
                f"{self.max_restarts}): {error}"
            ) from error
        self.restarts[index] += 1
        self._ray.kill(self._actors[index], no_restart=True)
        self._actors[index] = self._actor_class.remote(self._env_fns[index])

    # ------------------------------------------------------------------------ the rest
    def close(self) -> None:
        """Closes the envs and ends their actors."""
        if self.closed:
            return
        try:
            self._ray.get([actor.close.remote() for actor in self._actors], timeout=60)
        except Exception:  # noqa: BLE001 - a dead actor has nothing left to close
            pass
        for actor in self._actors:
            self._ray.kill(actor, no_restart=True)
        self.closed = True

    def get_images(self) -> Sequence[np.ndarray | None]:
        """Each env's ``render()``."""
        return self._ray.get([actor.render.remote() for actor in self._actors])

    def has_attr(self, attr_name: str) -> bool:
        """Whether every env has the attribute."""
        return all(self._ray.get([actor.has_attr.remote(attr_name) for actor in self._actors]))

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute of each env in ``indices``."""
        return self._ray.get([a.get_attr.remote(attr_name) for a in self._targets(indices)])

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Sets the attribute on each env in ``indices``."""
        self._ray.get([a.set_attr.remote(attr_name, value) for a in self._targets(indices)])

    def env_method(
        self,
        method_name: str,
        *method_args: Any,
        indices: VecEnvIndices = None,
        **method_kwargs: Any,
    ) -> list[Any]:
        """Calls the method on each env in ``indices``; their results."""
        return self._ray.get(
            [
                actor.env_method.remote(method_name, method_args, method_kwargs)
                for actor in self._targets(indices)
            ]
        )

    def env_is_wrapped(
        self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None
    ) -> list[bool]:
        """Whether each env in ``indices`` is wrapped in ``wrapper_class``."""
        return self._ray.get([a.is_wrapped.remote(wrapper_class) for a in self._targets(indices)])

    def _targets(self, indices: VecEnvIndices) -> list[Any]:
        return [self._actors[index] for index in self._get_indices(indices)]
