"""``tacgraph train``: a Stable-Baselines3 policy on the PegInsertion env, resumable.

Vectorised envs (``SubprocVecEnv`` for more than one), TensorBoard logs, an evaluation
callback, periodic checkpoints, ``--resume`` from the newest checkpoint, a progress bar, and
at the end the model, its config and a learning curve (evaluation return and insertion
success rate over steps) in ``--out``.
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from estimation.validate import check_positive_int

if TYPE_CHECKING:
    from matplotlib.figure import Figure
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


def env_id_of(config: TrainConfig) -> str:
    """The registered env id that ``config.algo`` trains on."""
    return ALGORITHMS[config.algo]


def run_title(config: TrainConfig) -> str:
    """The run in a line: algorithm, env id, object and budget."""
    return (
        f"{config.algo.upper()} on {env_id_of(config)}, {Path(config.object).stem}, "
        f"{config.timesteps:,} steps"
    )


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


class Evaluations(NamedTuple):
    """The points of ``eval/evaluations.npz`` (SB3's EvalCallback log), one row each.

    Attributes:
        timesteps: (N,) environment steps at each evaluation.
        results: (N, E) return of each of the E episodes.
        ep_lengths: (N, E) steps of each episode.
        successes: (N, E) whether each episode inserted; None where the log has none.
    """

    timesteps: np.ndarray
    results: np.ndarray
    ep_lengths: np.ndarray
    successes: np.ndarray | None

    @property
    def episodes(self) -> int:
        """Episodes per evaluation (E)."""
        return int(self.results.shape[1])


def load_evaluations(path: Path, up_to: int | None = None) -> Evaluations | None:
    """The evaluations saved at ``path``, those after step ``up_to`` left out.

    Returns:
        None if the file is missing or no evaluation is left.
    """
    if not path.exists():
        return None
    with np.load(path) as data:
        timesteps = np.asarray(data["timesteps"])
        arrays = [np.asarray(data[key]) for key in ("results", "ep_lengths")]
        successes = np.asarray(data["successes"], dtype=bool) if "successes" in data else None
    if successes is not None and len(successes) != len(timesteps):
        successes = None  # SB3 logs them only where the env reported them: they would not align
    keep = timesteps <= up_to if up_to is not None else np.ones(len(timesteps), dtype=bool)
    if not keep.any():
        return None
    return Evaluations(
        timesteps[keep],
        arrays[0][keep],
        arrays[1][keep],
        None if successes is None else successes[keep],
    )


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
        if (out / "eval" / "evaluations.npz").exists():
            plot_learning_curve(out, config)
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


def learning_curve_figure(evaluations: Evaluations, title: str) -> Figure:
    """Evaluation return (mean ± std) above the insertion success rate, over steps.

    Args:
        evaluations: The points to draw; without successes the lower panel says so.
        title: The figure's title (see :func:`run_title`).

    Returns:
        A figure of two panels sharing the step axis: the return (a mean line and a ±std
        band) and the success rate in [0, 1]; each legend states the episodes per point.
    """
    from matplotlib.figure import Figure  # no pyplot: no global backend or figure state

    steps, episodes = evaluations.timesteps, evaluations.episodes
    per_point = f"{episodes} episode{'s' if episodes > 1 else ''} per point"
    figure = Figure(figsize=(6.4, 5.0), layout="constrained")
    returns, rate = figure.subplots(2, 1, sharex=True, height_ratios=(3, 2))
    mean, std = evaluations.results.mean(axis=1), evaluations.results.std(axis=1)
    returns.plot(steps, mean, "o-", color="tab:blue", ms=3, label=f"mean return ({per_point})")
    returns.fill_between(steps, mean - std, mean + std, color="tab:blue", alpha=0.2, label="± std")
    returns.set_ylabel("return (deterministic policy)")
    returns.legend(loc="best", fontsize="small")
    if evaluations.successes is not None:
        rate.plot(
            steps,
            evaluations.successes.mean(axis=1),
            "o-",
            color="tab:green",
            ms=3,
            label=f"insertion success rate ({per_point})",
        )
        rate.legend(loc="best", fontsize="small")
    else:
        rate.text(0.5, 0.5, "no success information", ha="center", transform=rate.transAxes)
    rate.set_ylim(-0.05, 1.05)
    rate.set_ylabel("success rate")
    rate.set_xlabel("environment steps")
    for axis in (returns, rate):
        axis.grid(alpha=0.3)
    figure.suptitle(title)
    return figure


def plot_learning_curve(out: Path, config: TrainConfig) -> Path:
    """Writes ``learning_curve.png`` in ``out`` from ``eval/evaluations.npz`` and returns it.

    Raises:
        FileNotFoundError: If ``out`` holds no evaluations.
    """
    evaluations = load_evaluations(out / "eval" / "evaluations.npz")
    if evaluations is None:
        raise FileNotFoundError(f"no evaluations in {out / 'eval'}: train a run there first")
    target = out / "learning_curve.png"
    learning_curve_figure(evaluations, f"{out.name}: {run_title(config)}").savefig(target, dpi=110)
    return target
