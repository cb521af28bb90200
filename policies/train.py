"""``tacgraph train``: a Stable-Baselines3 policy on the PegInsertion env, resumable.

Vectorised envs (``SubprocVecEnv`` for more than one, or
:class:`~policies.distributed.vec_env.RayVecEnv`'s Ray actors with a Ray backend: the same
rollouts), TensorBoard logs, an evaluation
callback, periodic checkpoints, ``--resume`` from the newest checkpoint, a progress bar. A run
writes, in ``--out``:

- ``model.zip``: the final model; ``best_model.zip``: the one of the best evaluation so far;
- ``checkpoints/model_<steps>_steps.zip`` (with ``model_replay_buffer_<steps>_steps.npz``
  for the off-policy algorithms): every ``checkpoint_every`` steps and at the end;
- ``eval/evaluations.npz``: SB3's evaluation log (``timesteps``, ``results``,
  ``ep_lengths``, ``successes``), before the first step, every ``eval_every`` steps and at
  the end, each on the same grasps;
- ``monitor/<env>.monitor.csv``: every training episode (return, length, time);
- ``tb/``: TensorBoard logs; ``config.json``: the :class:`TrainConfig`;
- ``learning_curve.png``: evaluation return and insertion success rate over steps.

``--resume`` continues the run where its newest checkpoint left it: the Monitor logs are
appended to, and the evaluations up to that checkpoint are kept, so the curve covers the whole
run.
"""

from __future__ import annotations

import contextlib
import json
import re
import signal
import threading
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from estimation.validate import check_output_dir, check_positive_int
from policies.model_file import load_model, load_replay_buffer, save_replay_buffer

if TYPE_CHECKING:
    from matplotlib.figure import Figure
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback

    from policies.distributed.tasks import Backend

#: Algorithms by name, and the env id whose action space each fits.
ALGORITHMS = {
    "ppo": "TacGraph/PegInsertion-v0",
    "a2c": "TacGraph/PegInsertion-v0",
    "sac": "TacGraph/PegInsertion-v0",
    "td3": "TacGraph/PegInsertion-v0",
    "ddpg": "TacGraph/PegInsertion-v0",
    "dqn": "TacGraph/PegInsertionDiscrete-v0",
    "bc": "TacGraph/PegInsertionDiscrete-v0",
    "dagger": "TacGraph/PegInsertionDiscrete-v0",
}
#: The imitation algorithms (:mod:`policies.imitation`): no SB3 ``learn``, no env steps.
IMITATION = ("bc", "dagger")
_ON_POLICY = ("ppo", "a2c")

#: Checkpoints, and evaluations, in a run whose intervals are left to its length.
POINTS_PER_RUN = 10

#: The fields a resumed run must share with the run it continues (the checkpoint, the Monitor
#: logs and the carried evaluations depend on them); the others may change.
_FIXED_ON_RESUME = (
    "algo", "n_envs", "seed", "object", "particles", "eval_episodes", "n_steps", "discrete", "env",
)  # fmt: skip
#: The env fields a training run sets from its own options (``--object``, ``--particles``).
RUN_ENV_FIELDS = ("object", "estimator_kwargs", "score_steps")


def check_env_fields(env: Any) -> tuple[tuple[str, Any], ...]:
    """``env`` as (name, value) pairs of a valid PegInsertionConfig, or ValueError saying why.

    Values must be JSON scalars (numbers, strings, booleans, None), the form ``--env
    NAME=VALUE`` gives and ``config.json`` keeps.
    """
    try:
        pairs = tuple((str(name), value) for name, value in env)
    except (TypeError, ValueError) as error:
        raise ValueError(f"env must be (name, value) pairs, got {env!r}") from error
    if not pairs:
        return pairs  # nothing to check: the CLI's defaults import no simulator
    from tacgraph_gym.envs.peg_insertion import PegInsertionConfig

    known = {field.name for field in fields(PegInsertionConfig)}
    names = [name for name, _ in pairs]
    for name, value in pairs:
        if name not in known:
            raise ValueError(
                f"--env {name}: not a PegInsertionConfig field; choose from "
                f"{', '.join(sorted(known - set(RUN_ENV_FIELDS)))}"
            )
        if name in RUN_ENV_FIELDS:
            raise ValueError(f"--env {name}: set by the run itself (--object, --particles)")
        if names.count(name) > 1:
            raise ValueError(f"--env {name}: given twice")
        if value is not None and not isinstance(value, (bool, int, float, str)):
            raise ValueError(f"--env {name}={value!r}: a number, string, true/false or null")
    try:
        PegInsertionConfig(**dict(pairs))
    except (TypeError, ValueError) as error:
        raise ValueError(f"--env: {error}") from error
    return pairs


@dataclass(frozen=True)
class TrainConfig:
    """One training run.

    Attributes:
        algo: An SB3 algorithm name (see :data:`ALGORITHMS`).
        timesteps: Total environment steps (a step is a poke or the insertion).
        n_envs: Parallel envs (processes when more than one).
        out: Output folder (see the module docstring for what a run writes there).
        seed: Seeds the envs and the algorithm.
        object: The env's object (a name or a mesh path).
        particles: TacGraph's K inside the env (small K trains faster).
        checkpoint_every: Steps between checkpoints, over all envs (None: chosen from the
            budget, see :attr:`checkpoint_interval`). A final checkpoint is always written.
        eval_every: Steps between evaluations of the current policy (None: chosen from the
            budget, see :attr:`eval_interval`). A final evaluation is always made.
        eval_episodes: Episodes per evaluation.
        n_steps: Rollout length per env for on-policy algorithms (None: chosen from the
            budget, ``timesteps // (4 n_envs)`` clipped to [8, 256]).
        discrete: Train on ``TacGraph/PegInsertionDiscrete-v0`` (the canonical pokes, or
            insert); ``dqn`` and ``bc`` always do.
        init: Start from this saved model of the same algorithm (e.g. a ``bc`` run's
            ``model.zip``, for ``ppo`` with ``discrete``) instead of a fresh network.
        grasps: ``bc`` and ``dagger``: the demonstration grasps (:mod:`policies.imitation`).
        dagger_grasps: ``dagger``: the grasps the ``init`` policy plays for its own states
            (None: ``grasps``).
        env: Other :class:`~tacgraph_gym.envs.peg_insertion.PegInsertionConfig` fields of the
            training and evaluation envs, as (name, value) pairs: e.g. ``(("max_pokes", 2),
            ("clearance_mm", 2.0), ("information_weight", 0.0))`` trains at a budget of 2
            pokes and 2 mm clearance on the success bonus and the poke cost alone. The fields
            this run sets itself (:data:`RUN_ENV_FIELDS`) are refused.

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
    checkpoint_every: int | None = None
    eval_every: int | None = None
    eval_episodes: int = 5
    n_steps: int | None = None
    discrete: bool = False
    init: str | None = None
    grasps: int = 60
    dagger_grasps: int | None = None
    env: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self):
        if self.algo not in ALGORITHMS:
            raise ValueError(f"unknown --algo {self.algo!r}; choose one of {', '.join(ALGORITHMS)}")
        if self.init is not None and not Path(self.init).is_file():
            raise ValueError(f"--init {self.init}: no such model file")
        if self.init is not None and self.algo == "bc":
            raise ValueError(
                "--init starts an SB3 algorithm or dagger from a model; bc starts afresh"
            )
        if self.algo == "dagger" and self.init is None:
            raise ValueError("--algo dagger labels a learned policy's states: give --init PATH "
                             "(e.g. a --algo bc run's model.zip)")  # fmt: skip
        if self.dagger_grasps is not None:
            check_positive_int("dagger_grasps", self.dagger_grasps)
        for name in ("timesteps", "n_envs", "eval_episodes", "particles", "grasps"):
            check_positive_int(name, getattr(self, name))
        for name in ("checkpoint_every", "eval_every", "n_steps"):
            if getattr(self, name) is not None:
                check_positive_int(name, getattr(self, name))
        object.__setattr__(self, "env", check_env_fields(self.env))
        if self.env and self.algo in IMITATION:
            raise ValueError(
                f"--env sets the env of an SB3 run; --algo {self.algo} demonstrates in the "
                "discrete env at its own settings (policies.imitation.ImitationConfig)"
            )

    @property
    def checkpoint_interval(self) -> int:
        """Steps between checkpoints: ``checkpoint_every`` or :func:`interval_for` the run."""
        return _whole_calls(self.checkpoint_every, self.timesteps, self.n_envs)

    @property
    def eval_interval(self) -> int:
        """Steps between evaluations: ``eval_every`` or :func:`interval_for` the run."""
        return _whole_calls(self.eval_every, self.timesteps, self.n_envs)


def interval_for(timesteps: int, n_envs: int, points: int = POINTS_PER_RUN) -> int:
    """About ``timesteps / points`` steps, to one significant digit, in whole steps of every env.

    Args:
        timesteps: The run's budget in environment steps, over all envs.
        n_envs: Parallel envs: the callbacks count steps of all of them at once.
        points: How many intervals the run should hold.

    Returns:
        A positive multiple of ``n_envs`` (20,000 steps on 2 envs: 2,000; 16 on 1: 2).
    """
    target = max(1, round(timesteps / points))
    magnitude = 10 ** (len(str(target)) - 1)
    rounded = (target + magnitude // 2) // magnitude * magnitude
    return max(1, round(rounded / n_envs)) * n_envs


def _whole_calls(every: int | None, timesteps: int, n_envs: int) -> int:
    """``every`` (or the run's default) as the whole env-steps the callbacks can count."""
    if every is None:
        return interval_for(timesteps, n_envs)
    return max(1, every // n_envs) * n_envs


def env_id_of(config: TrainConfig) -> str:
    """The registered env id that ``config.algo`` trains on."""
    return "TacGraph/PegInsertionDiscrete-v0" if config.discrete else ALGORITHMS[config.algo]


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


def env_kwargs(config: TrainConfig) -> dict[str, Any]:
    """The env's fields for a training run: ``config.env``, its object and K, no per-step scoring.

    Training reads no per-step errors from ``info``, so the env scores only the last step
    of each episode (``score_steps=False``). ``tacgraph bench`` times this configuration.
    """
    from estimation.tacgraph.config import TacGraphConfig

    return {
        **dict(config.env),
        "object": config.object,
        "estimator_kwargs": {"config": TacGraphConfig(particles=config.particles)},
        "score_steps": False,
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


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train` made: the model and the files of the run.

    Attributes:
        model: The trained SB3 model.
        steps: Environment steps the model has taken, over every resume.
        resumed_from: The step of the checkpoint this call resumed from (None: a new run).
        out: The run's folder; the paths below are in it.
        model_path: ``model.zip``, the final model.
        checkpoint: ``checkpoints/model_<steps>_steps.zip``, the final checkpoint.
        replay_buffer: The final checkpoint's replay buffer (off-policy algorithms only).
        checkpoints: Checkpoints in ``checkpoints/``, the final one included.
        best_model: ``best_model.zip``, the model of the best mean evaluation return.
        evaluations: ``eval/evaluations.npz``.
        evaluation_points: Evaluations in it, those before a resume included.
        curve: ``learning_curve.png``.
        config_path: ``config.json``.
        monitor: ``monitor/``, one episode log per env.
        monitor_episodes: Training episodes in the Monitor logs, over every resume.
        tensorboard: ``tb/``.
        checkpoint_every: Steps between checkpoints in this run.
        eval_every: Steps between evaluations in this run.
    """

    model: BaseAlgorithm
    steps: int
    resumed_from: int | None
    out: Path
    model_path: Path
    checkpoint: Path
    replay_buffer: Path | None
    checkpoints: int
    best_model: Path | None
    evaluations: Path
    evaluation_points: int
    curve: Path
    config_path: Path
    monitor: Path
    monitor_episodes: int
    tensorboard: Path
    checkpoint_every: int
    eval_every: int


def monitor_episodes(folder: Path) -> int:
    """Episode rows in the ``*.monitor.csv`` files in ``folder`` (two header lines each)."""
    rows = 0
    for path in folder.glob("*.monitor.csv"):
        with path.open() as file:
            rows += max(0, sum(1 for _ in file) - 2)
    return rows


def _check_out(out: Path, resume: bool) -> tuple[Path, int] | None:
    """Fails on an unusable ``out`` before any work; returns the checkpoint to resume from.

    Raises:
        ValueError: If ``out`` is a file, or a folder that cannot be written to.
        RuntimeError: For ``resume`` without a checkpoint in ``out``.
    """
    check_output_dir("--out", out)
    checkpoint = latest_checkpoint(out) if resume else None
    if resume and checkpoint is None:
        raise RuntimeError(
            f"--resume: no checkpoint in {out / 'checkpoints'}; train without --resume"
        )
    return checkpoint


def _check_resumable(config: TrainConfig, out: Path) -> None:
    """Raises ValueError if ``config`` differs from the run in ``out`` where it must not."""
    path = out / "config.json"
    if not path.exists():
        return
    earlier = json.loads(path.read_text())
    now = json.loads(json.dumps(asdict(config), default=str))  # as config.json holds it
    changed = [
        f"{name} was {earlier[name]!r}, now {now[name]!r}"
        for name in _FIXED_ON_RESUME
        if name in earlier and earlier[name] != now[name]
    ]
    if changed:
        raise ValueError(
            f"--resume continues the run in {out} as it began: {'; '.join(changed)} "
            "(only --timesteps, --checkpoint-every and --eval-every may change)"
        )


def train(
    config: TrainConfig,
    resume: bool = False,
    progress: bool = True,
    backend: Backend | None = None,
) -> TrainResult:
    """Trains (or resumes) a model and writes the run's files (see the module docstring).

    Args:
        config: The run.
        resume: Continue from the newest checkpoint in ``config.out``: its Monitor logs are
            appended to and its evaluations up to that checkpoint kept.
        progress: Show a tqdm progress bar over environment steps.
        backend: ``Backend("ray", address=...)`` runs the training envs in Ray actors (one
            CPU each; a local instance gets ``n_envs`` CPUs); None or ``process``: spawned
            processes. The evaluation env runs in this process either way. On a cluster the
            Monitor CSVs are written on the nodes the actors run on.

    Returns:
        The model and where each file of the run is.

    Raises:
        RuntimeError: Without stable-baselines3, or for ``resume`` without a checkpoint.
        ValueError: Before any training, for an ``out`` that is a file or cannot be written
            to, or for ``resume`` with a config that differs from the run's where it must not.
    """
    if config.algo in IMITATION:
        raise ValueError(
            f"--algo {config.algo} is imitation: policies.imitation.train_imitation runs it "
            "(tacgraph train --algo bc does)"
        )
    sb3 = import_sb3()
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    out = Path(config.out)
    checkpoint = _check_out(out, resume)
    if checkpoint is not None:
        _check_resumable(config, out)
    done_steps = 0 if checkpoint is None else checkpoint[1]
    earlier = (
        None
        if checkpoint is None  # a fresh run: SB3 overwrites the earlier log
        else load_evaluations(out / "eval" / "evaluations.npz", up_to=done_steps)
    )
    env_id = "tacgraph_gym:" + env_id_of(config)
    kwargs_of_env = env_kwargs(config)
    vec_env_cls: type = SubprocVecEnv if config.n_envs > 1 else DummyVecEnv
    # spawn: each worker is a fresh interpreter, started while SIGINT is ignored (a
    # forkserver started earlier would pass its own handler on instead).
    vec_env_kwargs = {"start_method": "spawn"} if config.n_envs > 1 else None
    with contextlib.ExitStack() as cluster:
        # Ctrl-C stops the driver, which checkpoints: the envs' processes (and a local Ray
        # instance's) start with SIGINT ignored.
        with _child_ignores_sigint():
            if backend is not None and backend.name == "ray":
                from policies.distributed.ray_runtime import ray_session
                from policies.distributed.vec_env import RayVecEnv

                cluster.enter_context(ray_session(backend.address, num_cpus=config.n_envs))
                vec_env_cls, vec_env_kwargs = RayVecEnv, None
            monitor_kwargs = {"override_existing": checkpoint is None}
            env = make_vec_env(
                env_id,
                n_envs=config.n_envs,
                seed=config.seed,
                vec_env_cls=vec_env_cls,
                env_kwargs=kwargs_of_env,
                monitor_dir=str(out / "monitor"),
                monitor_kwargs=monitor_kwargs,
                vec_env_kwargs=vec_env_kwargs,
            )
        # The env functions read this dict when they run: an env built again later (a Ray
        # actor restarted) appends to its Monitor log instead of starting it afresh.
        monitor_kwargs["override_existing"] = False
        try:
            eval_env = make_vec_env(
                env_id, n_envs=1, seed=eval_seed_of(config), env_kwargs=kwargs_of_env
            )
        except BaseException:
            env.close()
            raise
        return _learn(config, sb3, env, eval_env, out, checkpoint, earlier, progress)


def _learn(
    config: TrainConfig,
    sb3: ModuleType,
    env: Any,
    eval_env: Any,
    out: Path,
    checkpoint: tuple[Path, int] | None,
    earlier: Evaluations | None,
    progress: bool,
) -> TrainResult:
    """Builds or loads the model, learns, saves; closes both envs whatever happens."""
    from stable_baselines3.common.callbacks import CallbackList

    done_steps = 0 if checkpoint is None else checkpoint[1]
    algorithm = getattr(sb3, config.algo.upper())
    try:
        if checkpoint is None and config.init is not None:
            # This run's rollout sizes replace the saved model's (kwargs of load do).
            model = load_model(
                config.algo, config.init, env.observation_space, (env.action_space,), env=env,
                tensorboard_log=str(out / "tb"), seed=config.seed, **_on_policy_kwargs(config),
            )  # fmt: skip
        elif checkpoint is not None:
            model = load_model(
                config.algo, checkpoint[0], env.observation_space, (env.action_space,), env=env,
                tensorboard_log=str(out / "tb"),
            )  # fmt: skip
            buffer = out / "checkpoints" / f"model_replay_buffer_{done_steps}_steps.npz"
            if buffer.exists() and getattr(model, "replay_buffer", None) is not None:
                load_replay_buffer(model.replay_buffer, buffer)
        else:
            model = algorithm(
                "MultiInputPolicy",
                env,
                seed=config.seed,
                verbose=0,
                tensorboard_log=str(out / "tb"),
                **_on_policy_kwargs(config),
            )
        config_path = out / "config.json"
        config_path.write_text(json.dumps(asdict(config), indent=2, default=str) + "\n")

        with _StopRequest() as request:
            checkpoints = _final_checkpoint_callback(config, out)
            evaluation = _final_eval_callback(config, out, eval_env, earlier, request)
            callbacks: list[BaseCallback] = [_stop_callback(request), checkpoints, evaluation]
            if progress:
                callbacks.append(_progress_callback(config.timesteps, done_steps))
            model.learn(
                total_timesteps=max(0, config.timesteps - done_steps),
                callback=CallbackList(callbacks),
                reset_num_timesteps=checkpoint is None,
                tb_log_name=config.algo,
            )
        if request.signal is not None and model.num_timesteps < config.timesteps:
            name = signal.Signals(request.signal).name
            raise TrainingInterrupted(
                f"stopped by {name} at step {model.num_timesteps}; the checkpoint "
                f"{out / 'checkpoints' / f'model_{model.num_timesteps}_steps.zip'} is written: "
                "continue with the same command and --resume"
            )
        model_path = out / "model.zip"
        model.save(model_path)
        curve = plot_learning_curve(out, config)
    finally:
        env.close()
        eval_env.close()
    steps = int(model.num_timesteps)
    final = out / "checkpoints" / f"model_{steps}_steps.zip"
    buffer = out / "checkpoints" / f"model_replay_buffer_{steps}_steps.npz"
    best = out / "best_model.zip"
    return TrainResult(
        model=model,
        steps=steps,
        resumed_from=None if checkpoint is None else done_steps,
        out=out,
        model_path=model_path,
        checkpoint=final,
        replay_buffer=buffer if buffer.exists() else None,
        checkpoints=len(list((out / "checkpoints").glob("model_*_steps.zip"))),
        best_model=best if best.exists() else None,
        evaluations=out / "eval" / "evaluations.npz",
        evaluation_points=len(evaluation.evaluations_timesteps),
        curve=curve,
        config_path=config_path,
        monitor=out / "monitor",
        monitor_episodes=monitor_episodes(out / "monitor"),
        tensorboard=out / "tb",
        checkpoint_every=config.checkpoint_interval,
        eval_every=config.eval_interval,
    )


def _on_policy_kwargs(config: TrainConfig) -> dict[str, int]:
    """``n_steps`` (and PPO's ``batch_size``) for a new on-policy model; nothing otherwise."""
    if config.algo not in _ON_POLICY:
        return {}
    n_steps = config.n_steps or int(np.clip(config.timesteps // (4 * config.n_envs), 8, 256))
    kwargs = {"n_steps": n_steps}
    if config.algo == "ppo":
        kwargs["batch_size"] = min(64, n_steps * config.n_envs)
    return kwargs


@contextlib.contextmanager
def _child_ignores_sigint():
    """SIGINT ignored while the vector env starts its processes, which inherit that.

    A Ctrl-C reaches the whole process group: the env workers would die at once and break
    the rollout, where the driver alone should stop, at its next step, with a checkpoint.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _final_checkpoint_callback(config: TrainConfig, out: Path) -> CheckpointCallback:
    """SB3's CheckpointCallback, which also saves the model as training ends."""
    from stable_baselines3.common.callbacks import CheckpointCallback

    class FinalCheckpoint(CheckpointCallback):
        """Also saves as training ends; the replay buffer as plain arrays, not a pickle."""

        def _on_step(self) -> bool:
            saving = self.n_calls % self.save_freq == 0
            result = super()._on_step()
            buffer = getattr(self.model, "replay_buffer", None)
            if saving and buffer is not None and config.algo not in _ON_POLICY:
                path = self._checkpoint_path("replay_buffer_", extension="npz")
                save_replay_buffer(buffer, path)
            return result

        def _on_training_end(self) -> None:
            self.num_timesteps = self.model.num_timesteps
            if not Path(self._checkpoint_path(extension="zip")).exists():
                # The parent saves when n_calls is a multiple of save_freq: make it one.
                every, self.save_freq = self.save_freq, max(1, self.n_calls)
                try:
                    self._on_step()
                finally:
                    self.save_freq = every

    return FinalCheckpoint(
        save_freq=config.checkpoint_interval // config.n_envs,
        save_path=str(out / "checkpoints"),
        name_prefix="model",
        save_replay_buffer=False,  # _on_step saves it without pickling
    )


class TrainingInterrupted(RuntimeError):
    """``train`` stopped on SIGTERM or SIGINT after writing a checkpoint to resume from."""


class _StopRequest:
    """Turns SIGTERM and SIGINT into a request that the training loop honours at its next step.

    The handlers are installed for the ``with`` block (in the main thread only; elsewhere it
    does nothing) and the previous ones restored after it. A second SIGTERM or SIGINT while
    a stop is pending stops at once: the previous handler runs if it is a function, then a
    KeyboardInterrupt is raised.
    """

    def __init__(self) -> None:
        self.signal: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> _StopRequest:
        if threading.current_thread() is threading.main_thread():
            for number in (signal.SIGTERM, signal.SIGINT):
                self._previous[number] = signal.signal(number, self._handle)
        return self

    def _handle(self, number: int, frame: Any) -> None:
        if self.signal is not None:
            previous = self._previous.get(number)
            if callable(previous):
                previous(number, frame)
            raise KeyboardInterrupt
        self.signal = number

    def __exit__(self, *exc: Any) -> None:
        for number, previous in self._previous.items():
            signal.signal(number, previous)


def _stop_callback(request: _StopRequest) -> BaseCallback:
    """Ends ``learn`` at the first step after a stop request (its callbacks then checkpoint)."""
    from stable_baselines3.common.callbacks import BaseCallback

    class StopOnSignal(BaseCallback):
        def _on_step(self) -> bool:
            return request.signal is None

    return StopOnSignal()


def eval_seed_of(config: TrainConfig) -> int:
    """The seed of the evaluation env's grasps, the same at every evaluation of a run."""
    return config.seed + 10_000


def _final_eval_callback(
    config: TrainConfig,
    out: Path,
    eval_env: Any,
    earlier: Evaluations | None,
    request: _StopRequest | None = None,
) -> EvalCallback:
    """SB3's EvalCallback, which starts from ``earlier`` and also evaluates as training ends.

    A new run is evaluated before its first step too, so the curve starts from the initial
    (e.g. ``--init``) policy. Every evaluation plays the same grasps (the eval env reseeded
    with ``eval_seed``), so the points differ by the policy alone, not by the grasps drawn.
    SB3 rewrites ``evaluations.npz`` from its own lists at each evaluation, so a resumed run's
    callback starts with the earlier points in them; its best return starts at theirs, so
    ``best_model.zip`` is replaced only by a better one.
    """
    from stable_baselines3.common.callbacks import EvalCallback

    eval_seed = eval_seed_of(config)

    class FinalEval(EvalCallback):
        def _on_step(self) -> bool:
            if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
                self.eval_env.seed(eval_seed)  # every evaluation plays the same grasps
            return super()._on_step()

        def _on_training_start(self) -> None:
            super()._on_training_start()
            if self.model.num_timesteps == 0 and not self.evaluations_timesteps:
                self._evaluate_now()  # the curve starts where the policy starts

        def _on_training_end(self) -> None:
            self.num_timesteps = self.model.num_timesteps
            if request is not None and request.signal is not None:
                return  # stopped by a signal: checkpoint and go, the resumed run evaluates
            if self.evaluations_timesteps[-1:] != [self.num_timesteps]:
                self._evaluate_now()

        def _evaluate_now(self) -> None:
            # The parent evaluates when n_calls is a multiple of eval_freq: make it one.
            every, self.eval_freq = self.eval_freq, max(1, self.n_calls)
            try:
                self._on_step()
            finally:
                self.eval_freq = every

    callback = FinalEval(
        eval_env,
        best_model_save_path=str(out),
        log_path=str(out / "eval"),
        eval_freq=config.eval_interval // config.n_envs,
        n_eval_episodes=config.eval_episodes,
        deterministic=True,
        verbose=0,
    )
    if earlier is not None:
        callback.evaluations_timesteps = [int(step) for step in earlier.timesteps]
        callback.evaluations_results = [list(row) for row in earlier.results]
        callback.evaluations_length = [list(row) for row in earlier.ep_lengths]
        if earlier.successes is not None:
            callback.evaluations_successes = [list(row) for row in earlier.successes]
        callback.best_mean_reward = float(earlier.results.mean(axis=1).max())
    return callback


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
