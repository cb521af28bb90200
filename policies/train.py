"""``tacgraph train``: a Stable-Baselines3 policy on the PegInsertion env, resumable.

Vectorised envs (``SubprocVecEnv`` for more than one), TensorBoard logs, an evaluation
callback, periodic checkpoints, ``--resume`` from the newest checkpoint, a progress bar, and
at the end the model, its config and a learning-curve PNG in ``--out``.
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np

from estimation.validate import check_positive_int

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.callbacks import BaseCallback

#: Algorithms by name, and the env id whose action space each fits.
ALGORITHMS = {
    "ppo": "TacGraph/PegInsertion-v0",
    "a2c": "TacGraph/PegInsertion-v0",
    "sac": "TacGraph/PegInsertion-v0",
    "td3": "TacGraph/PegInsertion-v0",
    "ddpg": "TacGraph/PegInsertion-v0",
    "dqn": "TacGraph/PegInsertionDiscrete-v0",
}
_ON_POLICY = ("ppo", "a2c")


@dataclass(frozen=True)
class TrainConfig:
    """One training run.

    Attributes:
        algo: An SB3 algorithm name (see :data:`ALGORITHMS`).
        timesteps: Total environment steps (a step is a poke or the insertion).
        n_envs: Parallel envs (processes when more than one).
        out: Output folder: checkpoints/, tb/ (TensorBoard), eval/, model.zip, config.json,
            learning_curve.png.
        seed: Seeds the envs and the algorithm.
        object: The env's object (a name or a mesh path).
        particles: TacGraph's K inside the env (small K trains faster).
        checkpoint_every: Steps between checkpoints (per run, over all envs).
        eval_every: Steps between evaluations of the current policy.
        eval_episodes: Episodes per evaluation.
        n_steps: Rollout length per env for on-policy algorithms (None: chosen from the
            budget, ``timesteps // (4 n_envs)`` clipped to [8, 256]).

    Raises:
        ValueError: For an unknown algorithm or a count that is not a positive integer.
    """

    algo: str = "ppo"
    timesteps: int = 20_000
    n_envs: int = 2
    out: str = "runs/ppo"
    seed: int = 0
    object: str = "wrench"
    particles: int = 4
    checkpoint_every: int = 1_000
    eval_every: int = 1_000
    eval_episodes: int = 5
    n_steps: int | None = None

    def __post_init__(self):
        if self.algo not in ALGORITHMS:
            raise ValueError(f"unknown --algo {self.algo!r}; choose one of {', '.join(ALGORITHMS)}")
        for name in (
            "timesteps",
            "n_envs",
            "checkpoint_every",
            "eval_every",
            "eval_episodes",
            "particles",
        ):
            check_positive_int(name, getattr(self, name))
        if self.n_steps is not None:
            check_positive_int("n_steps", self.n_steps)


def import_sb3() -> ModuleType:
    """The ``stable_baselines3`` package, or RuntimeError with the command that installs it."""
    try:
        import stable_baselines3
    except ImportError as error:  # optional dependency: say how to get it
        raise RuntimeError('training needs stable-baselines3: pip install -e ".[train]"') from error
    return stable_baselines3


def _env_kwargs(config: TrainConfig) -> dict[str, Any]:
    from estimation.tacgraph.config import TacGraphConfig

    return {
        "object": config.object,
        "estimator_kwargs": {"config": TacGraphConfig(particles=config.particles)},
    }


def latest_checkpoint(out: Path) -> tuple[Path, int] | None:
    """The newest ``checkpoints/model_<steps>_steps.zip`` and its step count."""
    best = None
    for path in (out / "checkpoints").glob("model_*_steps.zip"):
        match = re.fullmatch(r"model_(\d+)_steps\.zip", path.name)
        if match and (best is None or int(match.group(1)) > best[1]):
            best = (path, int(match.group(1)))
    return best


def train(config: TrainConfig, resume: bool = False, progress: bool = True) -> BaseAlgorithm:
    """Trains (or resumes) and returns the SB3 model (see the module docstring).

    Args:
        config: The run.
        resume: Continue from the newest checkpoint in ``config.out``.
        progress: Show a tqdm progress bar over environment steps.

    Raises:
        RuntimeError: Without stable-baselines3, or for ``resume`` without a checkpoint.
    """
    sb3 = import_sb3()
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback, EvalCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    out = Path(config.out)
    checkpoint = latest_checkpoint(out) if resume else None
    if resume and checkpoint is None:
        raise RuntimeError(
            f"--resume: no checkpoint in {out / 'checkpoints'}; train without --resume"
        )
    out.mkdir(parents=True, exist_ok=True)
    env_id = "tacgraph_gym:" + ALGORITHMS[config.algo]
    env_kwargs = _env_kwargs(config)
    vec_cls = SubprocVecEnv if config.n_envs > 1 else DummyVecEnv
    env = make_vec_env(
        env_id,
        n_envs=config.n_envs,
        seed=config.seed,
        vec_env_cls=vec_cls,
        env_kwargs=env_kwargs,
        monitor_dir=str(out / "monitor"),
    )
    eval_env = make_vec_env(env_id, n_envs=1, seed=config.seed + 10_000, env_kwargs=env_kwargs)
    algorithm = getattr(sb3, config.algo.upper())

    done_steps = 0
    if checkpoint is not None:
        model = algorithm.load(checkpoint[0], env=env, tensorboard_log=str(out / "tb"))
        done_steps = checkpoint[1]
        buffer = out / "checkpoints" / f"model_replay_buffer_{done_steps}_steps.pkl"
        if buffer.exists() and hasattr(model, "load_replay_buffer"):
            model.load_replay_buffer(buffer)
    else:
        kwargs: dict[str, int] = {}
        if config.algo in _ON_POLICY:
            n_steps = config.n_steps or int(
                np.clip(config.timesteps // (4 * config.n_envs), 8, 256)
            )
            kwargs["n_steps"] = n_steps
            if config.algo == "ppo":
                kwargs["batch_size"] = min(64, n_steps * config.n_envs)
        model = algorithm(
            "MultiInputPolicy",
            env,
            seed=config.seed,
            verbose=0,
            tensorboard_log=str(out / "tb"),
            **kwargs,
        )
    (out / "config.json").write_text(json.dumps(asdict(config), indent=2, default=str) + "\n")

    callbacks: list[BaseCallback] = [
        CheckpointCallback(
            save_freq=max(1, config.checkpoint_every // config.n_envs),
            save_path=str(out / "checkpoints"),
            name_prefix="model",
            save_replay_buffer=config.algo not in _ON_POLICY,
        ),
        EvalCallback(
            eval_env,
            best_model_save_path=str(out),
            log_path=str(out / "eval"),
            eval_freq=max(1, config.eval_every // config.n_envs),
            n_eval_episodes=config.eval_episodes,
            deterministic=True,
            verbose=0,
        ),
    ]
    if progress:
        callbacks.append(_progress_callback(config.timesteps, done_steps))
    remaining = max(0, config.timesteps - done_steps)
    try:
        model.learn(
            total_timesteps=remaining,
            callback=CallbackList(callbacks),
            reset_num_timesteps=checkpoint is None,
            tb_log_name=config.algo,
        )
        model.save(out / "model.zip")
        plot_learning_curve(out)
    finally:
        env.close()
        eval_env.close()
    return model


def _progress_callback(total: int, initial: int) -> BaseCallback:
    """A tqdm bar over environment steps (SB3's own progress bar needs the rich package)."""
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

    class Progress(BaseCallback):
        def _on_training_start(self) -> None:
            self.bar = tqdm(total=total, initial=initial, desc="train", unit="step")

        def _on_step(self) -> bool:
            self.bar.update(self.training_env.num_envs)
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    return Progress()


def plot_learning_curve(out: Path) -> Path | None:
    """learning_curve.png: evaluation return (mean ± std) and the insertion rate over steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = out / "eval" / "evaluations.npz"
    if not path.exists():
        return None
    data = np.load(path)
    steps, results = data["timesteps"], data["results"]
    figure, axis = plt.subplots(figsize=(6, 3.6), constrained_layout=True)
    mean, std = results.mean(axis=1), results.std(axis=1)
    axis.plot(steps, mean, color="tab:blue", label="evaluation return")
    axis.fill_between(steps, mean - std, mean + std, color="tab:blue", alpha=0.2)
    axis.set_xlabel("environment steps")
    axis.set_ylabel("return (deterministic policy)")
    axis.set_title(f"{out.name}: PegInsertion-v0 learning curve")
    axis.grid(alpha=0.3)
    axis.legend(loc="lower right")
    target = out / "learning_curve.png"
    figure.savefig(target, dpi=110)
    plt.close(figure)
    return target
