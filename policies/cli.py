"""The ``tacgraph`` command: one entry point, one subcommand per job.

Each subcommand is a plain function taking parsed arguments, so tests call them directly.
Every flag's default is read from the field of the config dataclass it sets
(:class:`~policies.evaluation.config.EvaluationConfig`, :class:`~policies.bench.BenchConfig`,
:class:`~policies.train.TrainConfig`, :class:`~tacgraph_gym.tactile.data.TactileDataConfig`,
:class:`~estimation.tactile.training.TactileTrainConfig`,
:class:`~policies.evaluation.tactile.TactileEvalConfig`), so the two cannot disagree, and
``--help`` shows it.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import tacgraph_gym
from estimation.validate import check_output_dir, check_output_file
from tacgraph_gym.tactile.markers import MARKER_FIELDS

if TYPE_CHECKING:
    from estimation.tactile.calibration import CalibrationConfig
    from estimation.tactile.training import TactileTrainConfig
    from policies.bench import BenchConfig
    from policies.distributed.scaling import ScalingConfig
    from policies.distributed.tasks import Backend
    from policies.evaluation.config import EvaluationConfig
    from policies.evaluation.markers import MarkerEvalConfig
    from policies.evaluation.robustness import RobustnessConfig
    from policies.evaluation.tactile import TactileEvalConfig
    from policies.soak import SoakConfig
    from policies.stamp import Stamp
    from policies.train import TrainConfig
    from tacgraph_gym.tactile.data import TactileDataConfig

__all__ = ["build_parser", "main"]


# ----------------------------------------------------------------------------- subcommands
def _render(args: argparse.Namespace) -> int:
    from tacgraph_gym.sim.render import render_episode

    paths = render_episode(args.object, seed=args.seed, out_dir=args.out)
    print(f"wrote {len(paths)} images to {args.out}")
    for path in paths:
        print(f"  {path}")
    return 0


def _bench_config(args: argparse.Namespace) -> BenchConfig:
    from policies.bench import BenchConfig

    return BenchConfig(
        objects=tuple(_split(args.objects)),
        repeats=args.repeats,
        one_core=not args.all_cores,
        estimators=() if args.estimators == "none" else tuple(_split(args.estimators)),
        particles=tuple(int(k) for k in _split(args.particles)),
        steps=tuple(int(t) for t in _split(args.steps)),
        policies=tuple(_split(args.policies)),
    )


def _bench(args: argparse.Namespace) -> int:
    from policies.bench import bench_markdown, run_benchmark

    config = _bench_config(args)
    outputs = _prepare_outputs(args.json, args.markdown)
    result = run_benchmark(config, command=args.command_line)
    report = bench_markdown(result)
    print(report)
    if args.json:
        _write_atomically(args.json, json.dumps(result, indent=2) + "\n")
    if args.markdown:
        _write_atomically(args.markdown, report)
    for path in outputs:
        print(f"wrote {path}")
    return 0


def _evaluation_config(args: argparse.Namespace) -> EvaluationConfig:
    from policies.evaluation.config import EvaluationConfig

    return EvaluationConfig(
        objects=tuple(_split(args.objects)),
        estimators=tuple(_split(args.estimators)),
        regimes=tuple(_split(args.regimes)),
        tactile=args.tactile,
        policies=tuple(_split(args.policies)),
        budgets=tuple(_numbers("--budgets", args.budgets, int)),
        clearances_mm=tuple(_numbers("--clearances", args.clearances, float)),
        episodes=args.episodes,
        seed=args.seed,
        workers=args.workers,
        sensor_band=None if args.sensor_band is None else _pair(args.sensor_band, "--sensor-band"),
        marker_field=args.marker_field,
        simulate_return=args.simulate_return,
    )


def _numbers(flag: str, text: str, kind: type) -> list:
    """A comma-separated list of numbers, or ValueError naming the flag."""
    try:
        return [kind(item) for item in _split(text)]
    except ValueError:
        raise ValueError(
            f"{flag} takes comma-separated {kind.__name__}s (e.g. 1,2,3), got {text!r}"
        ) from None


def _backend(args: argparse.Namespace, workers: int) -> Backend:
    """The backend the flags ask for, checked (and Ray's presence) before any work."""
    from policies.distributed.ray_runtime import check_reachable, import_ray
    from policies.distributed.tasks import Backend

    backend = Backend(args.backend, workers=workers, address=args.address)
    if backend.name == "ray":
        import_ray()
        if backend.address is not None:
            check_reachable(backend.address)
    return backend


def _evaluate(args: argparse.Namespace) -> int:
    from policies.evaluation.journal import Journal, journal_path
    from policies.evaluation.runner import run_evaluation

    config = _evaluation_config(args)
    backend = _backend(args, config.workers)
    outputs = _prepare_outputs(args.json, args.markdown, args.html, args.figure)
    record_dir = None if args.record is None else check_output_dir("--record", args.record)
    if args.resume and not outputs:
        raise ValueError(
            "--resume completes a run that wrote --json, --markdown, --html or --figure"
        )
    # Episodes go to a journal beside the first output as they finish (policies.evaluation.journal).
    journal = Journal(journal_path(outputs[0]), config, args.resume) if outputs else None
    try:
        result = run_evaluation(
            config, command=args.command_line, journal=journal, backend=backend,
            thumbnails=args.html_pictures if args.html else "none", record_dir=record_dir,
        )  # fmt: skip
        _write_evaluation_outputs(result, args)
    except BaseException:
        if journal is not None:
            journal.close()  # what finished stays, for --resume
        raise
    if journal is not None:
        journal.close(delete=True)
    for path in outputs:
        print(f"wrote {path}")
    return 0


def _write_evaluation_outputs(result: Any, args: argparse.Namespace) -> None:
    """Prints the tables; writes --json, --markdown, --html and --figure (evaluate, report)."""
    from policies.evaluation.report import evaluation_markdown

    report = evaluation_markdown(result)
    print(report)
    if args.json:
        _write_atomically(args.json, json.dumps(result.to_json(), indent=1) + "\n")
    if args.markdown:
        _write_atomically(args.markdown, report)
    if args.html:
        from policies.evaluation.html_report import evaluation_html

        _write_atomically(args.html, evaluation_html(result))
    if args.figure:
        from policies.evaluation.active_touch import active_touch_figure

        active_touch_figure(result, args.figure)


def _report(args: argparse.Namespace) -> int:
    from policies.evaluation.merge import load_result, merge_results
    from policies.stamp import Stamp

    outputs = _prepare_outputs(args.json, args.markdown, args.html, args.figure)
    inputs = [Path(path) for path in args.results]
    clash = sorted({path.resolve() for path in inputs} & {path.resolve() for path in outputs})
    if clash:
        raise ValueError(f"an output would overwrite an input: {', '.join(map(str, clash))}")
    runs = [(str(path), load_result(path)) for path in inputs]
    result = merge_results(runs, Stamp.collect(args.command_line))
    _write_evaluation_outputs(result, args)
    for path in outputs:
        print(f"wrote {path}")
    return 0


def _write_page(
    args: argparse.Namespace, stamp: Stamp, result: dict[str, Any], report: str
) -> None:
    """Prints a results page, and writes it (``--markdown``) and its figures (``--json``)."""
    print(report)
    if args.json:
        _write_atomically(args.json, json.dumps({"stamp": stamp.to_json(), **result}, indent=1))
    if args.markdown:
        _write_atomically(args.markdown, report)


def _agreement(args: argparse.Namespace) -> int:
    from policies.evaluation.agreement import agreement_markdown, compare_runs
    from policies.evaluation.merge import load_result
    from policies.stamp import Stamp

    outputs = _prepare_outputs(args.json, args.markdown)
    inputs = [Path(args.full), Path(args.fast)]
    clash = sorted({path.resolve() for path in inputs} & {path.resolve() for path in outputs})
    if clash:
        raise ValueError(f"an output would overwrite an input: {', '.join(map(str, clash))}")
    stamp = Stamp.collect(args.command_line)
    result = compare_runs(load_result(inputs[0]), load_result(inputs[1]))
    report = agreement_markdown(result, stamp.markdown())
    _write_page(args, stamp, result, report)
    for path in outputs:
        print(f"wrote {path}")
    return 0


def _replay(args: argparse.Namespace) -> int:
    from policies.replay import replay

    outputs = _prepare_outputs(args.json, args.markdown, args.html, args.figure)
    result = replay(
        [Path(path) for path in args.recordings],
        tuple(_split(args.estimators)),
        tactile=args.tactile,
        command=args.command_line,
        marker_field=args.marker_field,
    )
    _write_evaluation_outputs(result, args)
    for path in outputs:
        print(f"wrote {path}")
    return 0


def _headline(args: argparse.Namespace) -> int:
    from policies.evaluation.headline import headline_diff, read_block, replace_block
    from policies.evaluation.report import headline_markdown
    from policies.evaluation.runner import run_evaluation

    path = Path(args.check or args.write)
    text = path.read_text()
    read_block(text)  # fail before the run on a README without the markers
    config = _evaluation_config(args)
    backend = _backend(args, config.workers)
    result = run_evaluation(config, command=args.command_line, backend=backend)
    block = headline_markdown(result)
    if args.write:
        path.write_text(replace_block(text, block))
        print(f"wrote the headline tables into {path}")
        return 0
    diff = headline_diff(read_block(text), block)
    if diff:
        print("\n".join(diff))
        print(
            f"{path}: the headline differs from the main job's results; "
            f"update it with: tacgraph headline --write {path}",
            file=sys.stderr,
        )
        return 1
    print(f"{path}: the headline matches the main job's results")
    return 0


def _env_field(text: str) -> tuple[str, Any]:
    """``FIELD=VALUE`` as (field, value): VALUE read as JSON (2, 0.5, true, null), else a string."""
    name, equals, value = text.partition("=")
    if not equals or not name:
        raise argparse.ArgumentTypeError(f"{text!r}: write FIELD=VALUE, e.g. max_pokes=2")
    try:
        return name, json.loads(value)
    except json.JSONDecodeError:
        return name, value


def _train_config(args: argparse.Namespace) -> TrainConfig:
    from policies.train import TrainConfig

    return TrainConfig(
        algo=args.algo,
        timesteps=args.timesteps,
        n_envs=args.n_envs,
        out=args.out,
        seed=args.seed,
        object=args.object,
        particles=args.particles,
        checkpoint_every=args.checkpoint_every,
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
        n_steps=args.n_steps,
        discrete=args.discrete,
        init=args.init,
        grasps=args.grasps,
        dagger_grasps=args.dagger_grasps,
        env=tuple(args.env),
    )


def _imitate(config: TrainConfig, quiet: bool, backend: Backend, target: str) -> int:
    from policies.imitation import TRAINING_OBJECTS, ImitationConfig, train_imitation

    objects = TRAINING_OBJECTS if config.object == "training" else (config.object,)
    dagger = config.algo == "dagger"
    imitation = ImitationConfig(
        objects=objects, grasps=config.grasps, seed=config.seed, particles=config.particles,
        target=target, init=config.init if dagger else None,
        dagger_grasps=(config.dagger_grasps or config.grasps) if dagger else 0,
    )  # fmt: skip
    summary = train_imitation(imitation, config.out, progress=not quiet, backend=backend)
    if target == "outcomes":
        fit = (
            f"the chosen action inserts from {summary['train_success']:.2f} of their states, "
            f"{summary['validation_success']:.2f} of held-out grasps' (a random action "
            f"{summary['random_success']:.2f}, the best in hindsight "
            f"{summary['hindsight_success']:.2f})"
        )
    else:
        fit = (
            f"accuracy {summary['train_accuracy']:.2f} on them, "
            f"{summary['validation_accuracy']:.2f} on held-out grasps"
        )
    own = summary["dagger_states"]
    own_states = f", {own} of them the --init policy's own states" if own else ""
    print(
        f"behaviour cloning on {summary['examples']} decisions of {summary['grasps']} grasps"
        f"{own_states} (the teacher inserted {summary['teacher_inserted']}): {fit}; wrote "
        f"{config.out}/model.zip (a PPO zip: --policies "
        f"ppo:{config.out}/model.zip, or fine-tune with --algo ppo --discrete --init), "
        "demonstrations.npz, config.json, curve.json and learning_curve.png"
    )
    return 0


def _train(args: argparse.Namespace) -> int:
    from policies.train import run_title, train

    config = _train_config(args)
    backend = _backend(args, config.n_envs)
    if config.algo in ("bc", "dagger"):
        return _imitate(config, quiet=args.quiet, backend=backend, target=args.bc_target)
    run = train(config, resume=args.resume, progress=not args.quiet, backend=backend)
    rows = [
        (run.model_path, "the final model"),
        (
            run.checkpoint,
            f"the final checkpoint ({_count(run.checkpoints, 'checkpoint')} in all, "
            f"every {run.checkpoint_every} steps and at the end)",
        ),
    ]
    if run.replay_buffer is not None:
        rows.append((run.replay_buffer, "its replay buffer"))
    if run.best_model is not None:
        rows.append(
            (run.best_model, "the model of the best mean evaluation return (step 0's included)")
        )
    rows += [
        (
            run.evaluations,
            f"{_count(run.evaluation_points, 'evaluation')} of "
            f"{_count(config.eval_episodes, 'episode')} on the same grasps (at the start, "
            f"every {run.eval_every} steps and at the end)",
        ),
        (run.curve, "evaluation return and success rate over steps"),
        (run.config_path, "this run's config"),
        (run.monitor, f"{_count(run.monitor_episodes, 'training episode')}, one CSV per env"),
        (run.tensorboard, f"TensorBoard: tensorboard --logdir {run.tensorboard}"),
    ]
    start = "" if run.resumed_from is None else f"from step {run.resumed_from} "
    print(f"{run_title(config)}: trained {start}to step {run.steps}; wrote")
    width = max(len(str(path)) for path, _ in rows)
    for path, what in rows:
        print(f"  {str(path):<{width}}  {what}")
    return 0


def _tactile_data_config(args: argparse.Namespace) -> TactileDataConfig:
    from tacgraph_gym.tactile.data import TactileDataConfig

    return TactileDataConfig(
        objects=tuple(_split(args.objects)),
        samples=args.samples,
        seed=args.seed,
        shard_size=args.shard_size,
        pokes_per_grasp=args.pokes_per_grasp,
        deltas_per_grasp=args.deltas_per_grasp,
        end_in_pad_probability=args.end_in_pad,
        marker_field=args.marker_field,
        stream_frames=args.stream_frames,
        sensors=args.sensors,
        sensor_band=_pair(args.sensor_band, "--sensor-band"),
    )


def _make_tactile_data(args: argparse.Namespace) -> int:
    from tacgraph_gym.tactile.data import make_tactile_data

    config = _tactile_data_config(args)
    backend = _backend(args, args.workers)
    paths = make_tactile_data(config, Path(args.out), progress=not args.quiet, backend=backend)
    print(f"wrote {len(paths)} shards ({config.samples} samples) to {args.out}")
    return 0


def _tactile_train_config(args: argparse.Namespace) -> TactileTrainConfig:
    from estimation.tactile.training import TactileTrainConfig

    return TactileTrainConfig(
        depth_epochs=args.depth_epochs,
        marker_epochs=args.marker_epochs,
        patience=args.patience,
        batch_size=args.batch_size,
        val_fraction=args.val_fraction,
        seed=args.seed,
        threads=args.threads,
        max_steps=args.max_steps,
        marker_weight_decay=args.marker_weight_decay,
    )


def _train_tactile(args: argparse.Namespace) -> int:
    from estimation.tactile.training import train_tactile

    config = _tactile_train_config(args)
    folders = [Path(folder) for folder in _split(args.data)]
    summary = train_tactile(folders, Path(args.out), config, progress=not args.quiet)
    print(json.dumps(summary, indent=1))
    print(f"wrote the weights, logs (*.csv) and summary.json to {args.out}")
    return 0


def _tactile_eval_config(args: argparse.Namespace) -> TactileEvalConfig:
    from policies.evaluation.tactile import TactileEvalConfig

    return TactileEvalConfig(
        objects=tuple(_split(args.objects)),
        grasps=args.grasps,
        seed=args.seed,
        threads=args.threads,
        weights=args.weights,
        marker_field=args.marker_field,
        sensor_band=None if args.sensor_band is None else _pair(args.sensor_band, "--sensor-band"),
    )


def _soak(args: argparse.Namespace) -> int:
    from policies.soak import run_soak, soak_markdown
    from policies.stamp import Stamp

    config = _soak_config(args)
    outputs = _prepare_outputs(args.markdown)
    stamp = Stamp.collect(args.command_line)
    report = soak_markdown(run_soak(config), stamp.markdown())
    print(report)
    if args.markdown:
        _write_atomically(args.markdown, report)
    for path in outputs:
        print(f"wrote {path}")
    return 0


def _scaling_config(args: argparse.Namespace) -> ScalingConfig:
    from policies.distributed.scaling import ScalingConfig

    return ScalingConfig(
        objects=tuple(_split(args.objects)),
        episodes=args.episodes,
        estimators=tuple(_split(args.estimators)),
        sweep_episodes=args.sweep_episodes,
    )


def _scaling(args: argparse.Namespace) -> int:
    from policies.distributed.ray_runtime import import_ray
    from policies.distributed.scaling import run_scaling, scaling_markdown
    from policies.stamp import Stamp

    config = _scaling_config(args)
    import_ray()
    outputs = _prepare_outputs(args.json, args.markdown)
    stamp = Stamp.collect(args.command_line)
    result = run_scaling(config, progress=not args.quiet)
    report = scaling_markdown(result, stamp.markdown())
    _write_page(args, stamp, result, report)
    for path in outputs:
        print(f"wrote {path}")
    return 0


def _calibration_config(args: argparse.Namespace) -> CalibrationConfig:
    from estimation.tactile.calibration import CalibrationConfig

    return CalibrationConfig(
        presses=args.fit_presses,
        held_out_fraction=args.held_out,
        epochs=args.epochs,
        lr_scale=args.lr_scale,
        seed=args.seed,
    )


def _calibrate_tactile(args: argparse.Namespace) -> int:
    from estimation.tactile.calibration import calibrate_tactile

    config = _calibration_config(args)
    weights = None if args.weights is None else Path(args.weights)
    report = calibrate_tactile(Path(args.presses), Path(args.out), weights, config)
    print(json.dumps(report, indent=1))
    print(f"wrote the calibrated models and calibration.json to {args.out}")
    return 0


def _robustness_config(args: argparse.Namespace) -> RobustnessConfig:
    from policies.evaluation.robustness import RobustnessConfig

    return RobustnessConfig(
        base=_evaluation_config(args), levels=tuple(_numbers("--levels", args.levels, float))
    )


def _robustness(args: argparse.Namespace) -> int:
    from policies.evaluation.robustness import (
        robustness_figure,
        robustness_markdown,
        run_robustness,
    )
    from policies.stamp import Stamp

    config = _robustness_config(args)
    outputs = _prepare_outputs(args.json, args.markdown, args.figure)
    results_dir = (
        None if args.results_dir is None else check_output_dir("--results-dir", args.results_dir)
    )
    stamp = Stamp.collect(args.command_line)
    result = run_robustness(
        config, progress=not args.quiet, command=args.command_line, results_dir=results_dir
    )
    report = robustness_markdown(result, stamp.markdown())
    _write_page(args, stamp, result, report)
    if args.figure:
        Path(args.figure).write_bytes(robustness_figure(result))
    for path in outputs:
        print(f"wrote {path}")
    return 0


def _track_markers_config(args: argparse.Namespace) -> MarkerEvalConfig:
    from policies.evaluation.config import OBJECT_GROUPS
    from policies.evaluation.markers import MarkerEvalConfig

    objects = [name for item in _split(args.objects) for name in OBJECT_GROUPS.get(item, (item,))]
    return MarkerEvalConfig(
        objects=tuple(objects),
        grasps=args.grasps,
        seed=args.seed,
        stream_frames=args.stream_frames,
        conditions=tuple(_split(args.conditions)),
    )


def _track_markers(args: argparse.Namespace) -> int:
    from policies.evaluation.markers import evaluate_markers, markers_markdown
    from policies.stamp import Stamp

    config = _track_markers_config(args)
    outputs = _prepare_outputs(args.json, args.markdown)
    stamp = Stamp.collect(args.command_line)
    result = evaluate_markers(config, progress=not args.quiet)
    report = markers_markdown(result, stamp.markdown())
    _write_page(args, stamp, result, report)
    for path in outputs:
        print(f"wrote {path}")
    return 0


def _eval_tactile(args: argparse.Namespace) -> int:
    from policies.evaluation.tactile import evaluate_tactile

    config = _tactile_eval_config(args)
    outputs = _prepare_outputs(args.json)
    result = evaluate_tactile(config, progress=not args.quiet)
    print(json.dumps(result, indent=1))
    if args.json:
        _write_atomically(args.json, json.dumps(result, indent=1) + "\n")
    for path in outputs:
        print(f"wrote {path}")
    return 0


#: Each subcommand's config from its parsed flags (what the defaults test compares).
def _soak_config(args: argparse.Namespace) -> SoakConfig:
    from policies.soak import SoakConfig

    return SoakConfig(episodes=args.episodes, cycles=args.cycles, seed=args.seed)


CONFIG_OF = {
    "soak": _soak_config,
    "bench": _bench_config,
    "evaluate": _evaluation_config,
    "headline": _evaluation_config,
    "train": _train_config,
    "make-tactile-data": _tactile_data_config,
    "train-tactile": _tactile_train_config,
    "eval-tactile": _tactile_eval_config,
    "scaling": _scaling_config,
    "track-markers": _track_markers_config,
    "robustness": _robustness_config,
    "calibrate-tactile": _calibration_config,
}


def _split(text: str) -> list[str]:
    return [item.strip() for item in text.split(",") if item.strip()]


def _pair(text: str, flag: str) -> tuple[float, float]:
    """A ``LOW,HIGH`` flag as two floats.

    Raises:
        ValueError: Naming the flag, for anything but two numbers.
    """
    try:
        low, high = (float(item) for item in _split(text))
    except ValueError:
        raise ValueError(f"{flag} takes two numbers LOW,HIGH, got {text!r}") from None
    return low, high


def _count(number: int, noun: str) -> str:
    """The count and the noun, plural unless one: 1 episode, 2 episodes."""
    return f"{number} {noun}{'' if number == 1 else 's'}"


def _joined(items: Iterable[object]) -> str:
    """A tuple default as the comma-separated text its flag takes."""
    return ",".join(str(item) for item in items)


def _prepare_outputs(*paths: str | None) -> list[Path]:
    """The output paths given, checked before a run rather than after it.

    Each must not be a folder and must differ from the others; its folder is made and a
    probe file written and removed there, so that a read-only or full location fails now.

    Raises:
        ValueError: Naming the path and what is wrong with it.
    """
    outputs = [Path(path) for path in paths if path]
    if len(set(outputs)) != len(outputs):
        raise ValueError(f"the output paths must differ, got {', '.join(map(str, outputs))}")
    for path in outputs:
        check_output_file("output", path)
    return outputs


def _write_atomically(path: str | os.PathLike, text: str) -> None:
    """Writes ``text`` to a temporary file beside ``path``, then moves it into place."""
    path = Path(path)
    umask = os.umask(0)
    os.umask(umask)
    with tempfile.NamedTemporaryFile(
        "w", dir=path.parent, prefix=f".{path.name}.", delete=False, encoding="utf-8"
    ) as partial:
        try:
            partial.write(text)
            partial.flush()
            os.fsync(partial.fileno())
            os.chmod(partial.name, 0o666 & ~umask)  # as open() would make it, not mkstemp's 0600
        except BaseException:
            os.unlink(partial.name)
            raise
    os.replace(partial.name, path)


# ----------------------------------------------------------------------------- the parser
class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows each flag's default, but not a "None" for flags that have none."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


def _add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of one evaluation run (``evaluate`` and ``headline``)."""
    from policies.evaluation.config import EvaluationConfig

    defaults = EvaluationConfig()
    parser.add_argument(
        "--objects",
        default=_joined(defaults.objects),
        help='object names, mesh paths (metres), "all" (the six) or "insertion" (the four)',
    )
    parser.add_argument(
        "--estimators", default=_joined(defaults.estimators), help="estimator names"
    )
    parser.add_argument(
        "--regimes", default=_joined(defaults.regimes), help="tactile and/or vision+tactile"
    )
    parser.add_argument(
        "--tactile",
        default=defaults.tactile,
        help="tactile source: learned (the trained models; the default where they are "
        "present) or oracle (the truth with the learned models' measured noise)",
    )
    parser.add_argument(
        "--sensor-band",
        default=None,
        help="LOW,HIGH: the learned source's sensors drawn per grasp in this band of the "
        "sensor variation (0,1: the training range; 1,1.5: held-out); default: the nominal pad",
    )
    parser.add_argument(
        "--marker-field",
        choices=MARKER_FIELDS,
        default=defaults.marker_field,
        help="what the learned source's marker models read: the renderer's true field, or "
        "the field tracked from the images",
    )
    parser.add_argument(
        "--policies",
        default=_joined(defaults.policies),
        help="scripted, random, info-gain, expected-success, hindsight (the ceiling: picks each "
        "poke knowing "
        "the outcome), best-fixed (the best order of the paper's pokes per object), or "
        "ALGO:PATH of a trained model",
    )
    parser.add_argument(
        "--budgets",
        default=_joined(map(str, defaults.budgets)),
        help="poke budgets, the most pokes a policy may make (e.g. 1,2,3); add random,hindsight "
        "to --policies for the floor and the ceiling",
    )
    parser.add_argument(
        "--clearances",
        default=_joined(f"{c:g}" for c in defaults.clearances_mm),
        help="the fixture's total clearance, mm (e.g. 3,2,1)",
    )
    parser.add_argument(
        "--simulate-return",
        action="store_true",
        help="simulate each poke's move back and the object's return to rest (the full "
        "path; by default the object is placed at rest: tacgraph agreement compares them)",
    )
    parser.add_argument(
        "--episodes", type=int, default=defaults.episodes, help="grasps per object and regime"
    )
    parser.add_argument(
        "--seed", type=int, default=defaults.seed, help="episode i grasps with seed S + i"
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=defaults.workers,
        help="grasps run at once: processes, or Ray tasks in flight (the results do not "
        "depend on it)",
    )
    _add_backend_arguments(parser)


def _add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    """``--backend`` and ``--address``: where a job's tasks run (policies.distributed)."""
    from policies.distributed.ray_runtime import BACKENDS

    parser.add_argument(
        "--backend",
        default="process",
        choices=BACKENDS,
        help='process: this machine\'s cores; ray: Ray tasks (pip install -e ".[ray]")',
    )
    parser.add_argument(
        "--address",
        default=None,
        help="with --backend ray: the cluster to join (ray start --head prints it; auto: "
        "the one on this machine); default: a local Ray instance",
    )


def build_parser() -> argparse.ArgumentParser:
    """The ``tacgraph`` parser, every subcommand's defaults read from its config dataclass."""
    from estimation.tactile.training import TactileTrainConfig
    from policies.bench import BenchConfig
    from policies.evaluation.tactile import TactileEvalConfig
    from policies.train import TrainConfig
    from tacgraph_gym.tactile.data import TactileDataConfig

    parser = argparse.ArgumentParser(
        prog="tacgraph",
        description="TacGraph-Gym: tactile peg insertion with the TacGraph estimator in the loop.",
    )
    parser.add_argument(
        "--version", action="version", version=f"%(prog)s {tacgraph_gym.__version__}"
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name: str, **kwargs: Any) -> argparse.ArgumentParser:
        return commands.add_parser(name, formatter_class=_HelpFormatter, **kwargs)

    render = command(
        "render",
        help="write PNGs of the scene, both pads (RGB, depth, markers) at rest and per paper poke",
    )
    render.add_argument(
        "--object", default="wrench", help="built-in object name or path to a mesh (metres)"
    )
    render.add_argument("--seed", type=int, default=0, help="grasp seed")
    render.add_argument("--out", default="render", help="output folder")
    render.set_defaults(func=_render)

    bench_defaults = BenchConfig()
    bench = command(
        "bench",
        help="time a grasp, a poke and rendering both pads (median, one core)",
        description="Times the hot paths, median over repeats, and prints the tables as "
        "Markdown, stamped with the command, version, commit, date and machine.",
    )
    bench.add_argument(
        "--objects",
        default=_joined(bench_defaults.objects),
        help='comma-separated object names, or "all"',
    )
    bench.add_argument(
        "--repeats", type=int, default=bench_defaults.repeats, help="grasps per object"
    )
    bench.add_argument("--json", default=None, help="also write the figures to this JSON file")
    bench.add_argument("--markdown", default=None, help="also write the tables to this file")
    bench.add_argument(
        "--all-cores", action="store_true", help="do not pin the process to one core"
    )
    bench.add_argument(
        "--estimators",
        default=_joined(bench_defaults.estimators) or "none",
        help='estimators whose update time to measure (comma-separated), or "none"',
    )
    bench.add_argument(
        "--particles",
        default=_joined(bench_defaults.particles),
        help="particle counts K of TacGraph's rows (the baselines keep their own settings)",
    )
    bench.add_argument(
        "--steps",
        default=_joined(bench_defaults.steps),
        help="steps T of the estimator rows (each the median over updates T-2..T+2)",
    )
    bench.add_argument(
        "--policies",
        default=_joined(bench_defaults.policies),
        help="policies whose choice of a poke to time (comma-separated; e.g. "
        "info-gain,ppo:runs/bc/model.zip)",
    )
    bench.set_defaults(func=_bench)

    evaluate = command(
        "evaluate",
        help="the paper's protocol (grasp, three pokes, insertion): Tables I-IV per estimator",
        description="Runs the paper's estimation and insertion protocol (section VI) and prints "
        "its Tables I-IV beside the paper's real-robot figures, stamped with the command, "
        "version, commit, date and machine. Lists are comma-separated. Without flags it runs "
        "the README's main job.",
    )
    _add_run_arguments(evaluate)
    evaluate.add_argument(
        "--json", default=None, help="write every episode and step here (with the stamp)"
    )
    evaluate.add_argument("--markdown", default=None, help="write the tables here")
    evaluate.add_argument(
        "--html",
        default=None,
        help="write a self-contained HTML report here: tables, figures, and pictured episodes",
    )
    evaluate.add_argument(
        "--html-pictures",
        default="first",
        choices=("first", "all"),
        help="with --html: picture the first grasp of each cell, or every episode of the "
        "policies (a picture is about 40 kB)",
    )
    evaluate.add_argument(
        "--figure",
        default=None,
        help="write a PNG of insertion success and final ADD against budget and clearance",
    )
    evaluate.add_argument(
        "--record",
        default=None,
        metavar="DIR",
        help="write each policy episode to DIR as an HDF5 recording (docs/recordings.md), "
        "for tacgraph replay",
    )
    evaluate.add_argument(
        "--resume",
        action="store_true",
        help="complete an interrupted run with the same flags: the episodes it finished "
        "(in <first output>.partial.jsonl) are kept, the rest are run",
    )
    evaluate.set_defaults(func=_evaluate)

    report = command(
        "report",
        help="merge results files (of evaluate --json, from any backend or machine) into "
        "evaluate's tables, figure and JSON",
        description="Reads one or more results files of tacgraph evaluate --json and prints "
        "the tables of the run they make together. The runs must share the package version, "
        "the tactile source and its noise, and together fill the grid of their objects, "
        "regimes, clearances, budgets, estimators, policies and seeds (one seed range); an "
        "episode found in two runs must agree. Otherwise it says how they differ.",
    )
    report.add_argument("results", nargs="+", metavar="RESULTS", help="results JSON files")
    report.add_argument("--json", default=None, help="write the merged results here")
    report.add_argument("--markdown", default=None, help="write the tables here")
    report.add_argument(
        "--html",
        default=None,
        help="write a self-contained HTML report here (with the pictures the runs made)",
    )
    report.add_argument(
        "--figure",
        default=None,
        help="write a PNG of insertion success and final ADD against budget and clearance",
    )
    report.set_defaults(func=_report)

    agreement = command(
        "agreement",
        help="a faster path against the full one: insertion outcomes and estimates of the "
        "same grasps, episode by episode",
        description="Pairs the episodes of two results files of tacgraph evaluate --json "
        "that ran the same grasps and settings but the path (e.g. one with --simulate-return) "
        "and reports how often the insertion outcome, the pokes and the final estimate agree, "
        "and each path's time. See policies/evaluation/agreement.py.",
    )
    agreement.add_argument("full", metavar="FULL", help="results JSON of the full path")
    agreement.add_argument("fast", metavar="FAST", help="results JSON of the faster path")
    agreement.add_argument("--json", default=None, help="also write the figures here")
    agreement.add_argument("--markdown", default=None, help="also write the page here")
    agreement.set_defaults(func=_agreement)

    replay = command(
        "replay",
        help="run estimators on recorded episodes (evaluate --record, or a robot's logs), "
        "without the simulator",
        description="Replays HDF5 recordings (docs/recordings.md) with each estimator, on the "
        "recorded tactile inputs or the learned models run on the recorded pad images, scores "
        "them against the recorded truth and prints evaluate's tables. Imports no PyBullet. "
        "Insertions are known only where the final estimate is the recorded one.",
    )
    replay.add_argument("recordings", nargs="+", metavar="FILE", help="recordings (.h5)")
    replay.add_argument("--estimators", default="tacgraph", help="estimator names")
    replay.add_argument(
        "--tactile",
        default="recorded",
        choices=("recorded", "learned"),
        help="recorded: the loop's tactile inputs; learned: the learned models on the "
        "recorded pad images",
    )
    replay.add_argument(
        "--marker-field",
        choices=MARKER_FIELDS,
        default=None,
        help="with --tactile learned: the recorded marker fields (renderer), or fields tracked "
        "from the recorded images and streams (tracked); default: what the recorded run used",
    )
    replay.add_argument("--json", default=None, help="write the results here")
    replay.add_argument("--markdown", default=None, help="write the tables here")
    replay.add_argument("--html", default=None, help="write a self-contained HTML report here")
    replay.add_argument("--figure", default=None, help="write the active-touch PNG here")
    replay.set_defaults(func=_replay)

    headline = command(
        "headline",
        help="run the main job and write or check the README's headline tables",
        description="Runs the README's main job (plain tacgraph evaluate; the run flags are "
        "evaluate's) and renders Table I (final ADD) and Table IV (insertion). --write puts "
        "them between the <!-- headline:start --> and <!-- headline:end --> lines of the "
        "file; --check exits 1 with a diff where the file's tables differ (the stamp line "
        "with the date, commit and machine is not compared).",
    )
    target = headline.add_mutually_exclusive_group(required=True)
    target.add_argument("--check", metavar="README", help="compare the file's headline")
    target.add_argument("--write", metavar="README", help="replace the file's headline")
    _add_run_arguments(headline)
    headline.set_defaults(func=_headline)

    train_defaults = TrainConfig()
    train = command(
        "train", help="train a Stable-Baselines3 policy on TacGraph/PegInsertion (resumable)"
    )
    train.add_argument(
        "--algo",
        default=train_defaults.algo,
        help="ppo, a2c, sac, td3, ddpg, dqn, bc (imitation of the hindsight search; --object "
        "training: the paper's training objects and procedural-train) or dagger (bc's "
        "demonstrations and the states the --init policy reaches, labelled alike)",
    )
    train.add_argument(
        "--timesteps", type=int, default=train_defaults.timesteps, help="total env steps"
    )
    train.add_argument(
        "--n-envs",
        type=int,
        default=train_defaults.n_envs,
        help="parallel envs (processes, or Ray actors); bc: demonstration grasps run at once",
    )
    train.add_argument(
        "--out",
        default=train_defaults.out,
        help="output folder of the run (checked before training: not a file, writable)",
    )
    train.add_argument(
        "--seed", type=int, default=train_defaults.seed, help="seed of envs and algorithm"
    )
    train.add_argument(
        "--object",
        default=train_defaults.object,
        help="object name, mesh path, a set (procedural-train, training: each reset draws one)",
    )
    train.add_argument(
        "--particles",
        type=int,
        default=train_defaults.particles,
        help="TacGraph particles in the env",
    )
    train.add_argument(
        "--checkpoint-every",
        type=int,
        default=train_defaults.checkpoint_every,
        help="env steps per checkpoint, over all envs (default: about a tenth of --timesteps); "
        "a final checkpoint is always written",
    )
    train.add_argument(
        "--eval-every",
        type=int,
        default=train_defaults.eval_every,
        help="env steps per evaluation (default: about a tenth of --timesteps); "
        "a final evaluation is always made",
    )
    train.add_argument(
        "--eval-episodes",
        type=int,
        default=train_defaults.eval_episodes,
        help="episodes per evaluation",
    )
    train.add_argument(
        "--n-steps",
        type=int,
        default=train_defaults.n_steps,
        help="on-policy rollout length per env (default: from the budget)",
    )
    train.add_argument(
        "--resume",
        action="store_true",
        help="continue from the newest checkpoint in --out, appending to its logs",
    )
    train.add_argument(
        "--discrete",
        action="store_true",
        help="train on TacGraph/PegInsertionDiscrete-v0 (dqn and bc always do)",
    )
    train.add_argument(
        "--init", default=train_defaults.init, help="start from this saved model (e.g. bc's)"
    )
    train.add_argument(
        "--grasps",
        type=int,
        default=train_defaults.grasps,
        help="bc: demonstration grasps (the hindsight search on each)",
    )
    train.add_argument(
        "--dagger-grasps",
        type=int,
        default=None,
        help="dagger: grasps the --init policy plays for its own states (default: --grasps)",
    )
    train.add_argument(
        "--env",
        action="append",
        type=_env_field,
        default=[],
        metavar="FIELD=VALUE",
        help="another field of the training and evaluation envs (PegInsertionConfig), "
        "repeatable: e.g. --env clearance_mm=2 --env information_weight=0 --env poke_cost=0.5",
    )
    train.add_argument(
        "--bc-target",
        choices=("outcomes", "teacher"),
        default="outcomes",
        help="bc: fit each action's logit to whether it inserted (outcomes), or the "
        "teacher's action by cross-entropy (teacher)",
    )
    _add_backend_arguments(train)
    train.add_argument("--quiet", action="store_true", help="no progress bar")
    train.set_defaults(func=_train)

    data_defaults = TactileDataConfig()
    data = command(
        "make-tactile-data",
        help="labelled pad readings (random grasps, pokes, delta motions) for the tactile models",
        description="Generates the tactile models' training data as the paper collected it "
        "(section V-B), in resumable, seeded shards. See tacgraph_gym/tactile/data.py.",
    )
    data.add_argument(
        "--objects",
        default=_joined(data_defaults.objects),
        help="comma-separated objects to grasp (the default: the three train objects)",
    )
    data.add_argument("--samples", type=int, default=data_defaults.samples, help="total samples")
    data.add_argument("--out", required=True, help="output folder (rerun to resume)")
    data.add_argument("--seed", type=int, default=data_defaults.seed, help="data set seed")
    data.add_argument(
        "--shard-size", type=int, default=data_defaults.shard_size, help="samples per shard file"
    )
    data.add_argument(
        "--pokes-per-grasp",
        type=int,
        default=data_defaults.pokes_per_grasp,
        help="random pokes per grasp",
    )
    data.add_argument(
        "--deltas-per-grasp",
        type=int,
        default=data_defaults.deltas_per_grasp,
        help="random delta motions per grasp",
    )
    data.add_argument(
        "--end-in-pad",
        type=float,
        default=data_defaults.end_in_pad_probability,
        help="share of delta motions with the grasp slid so an object end lies in the pads",
    )
    data.add_argument(
        "--marker-field",
        choices=MARKER_FIELDS,
        default=data_defaults.marker_field,
        help="what the marker models read: the renderer's true field, or the field tracked "
        "from the images",
    )
    data.add_argument(
        "--stream-frames",
        type=int,
        default=data_defaults.stream_frames,
        help="images the tracker follows per poke and delta motion (only with --marker-field "
        "tracked)",
    )
    data.add_argument(
        "--sensors",
        choices=("nominal", "varied", "one"),
        default=data_defaults.sensors,
        help="every shard seen by the default pad, by its own randomly drawn sensor pair, or "
        "by one pair drawn from --seed (a user's own sensor)",
    )
    data.add_argument(
        "--sensor-band",
        default=_joined(data_defaults.sensor_band),
        help="LOW,HIGH: the fraction of each sensor parameter's spread a draw moves (0,1: the "
        "training range; 1,1.5: held-out sensors just outside it); not used with --sensors "
        "nominal",
    )
    data.add_argument(
        "--workers",
        type=int,
        default=1,
        help="shards made at once: processes, or Ray tasks in flight (the files do not "
        "depend on it)",
    )
    _add_backend_arguments(data)
    data.add_argument("--quiet", action="store_true", help="no progress bar")
    data.set_defaults(func=_make_tactile_data)

    tactile_defaults = TactileTrainConfig()
    train_tactile = command(
        "train-tactile",
        help="train the depth, displacement and wrench models (resumable, early stopping)",
        description="Trains the three tactile models on make-tactile-data shards, with a "
        "validation split by grasp, early stopping, CSV logs and resumable checkpoints; "
        "writes depth.pt, displacement.pt, wrench.pt and summary.json to --out.",
    )
    train_tactile.add_argument(
        "--data", required=True, help="folder(s) of make-tactile-data shards, comma-separated"
    )
    train_tactile.add_argument(
        "--out", required=True, help="output folder (estimation/tactile/weights ships them)"
    )
    train_tactile.add_argument(
        "--depth-epochs",
        type=int,
        default=tactile_defaults.depth_epochs,
        help="most epochs of the depth model",
    )
    train_tactile.add_argument(
        "--marker-epochs",
        type=int,
        default=tactile_defaults.marker_epochs,
        help="most epochs of the displacement and wrench models, each",
    )
    train_tactile.add_argument(
        "--marker-weight-decay",
        type=float,
        default=tactile_defaults.marker_weight_decay,
        help="AdamW weight decay of the displacement and wrench models",
    )
    train_tactile.add_argument(
        "--patience",
        type=int,
        default=tactile_defaults.patience,
        help="stop after this many epochs without progress",
    )
    train_tactile.add_argument(
        "--batch-size", type=int, default=tactile_defaults.batch_size, help="samples per step"
    )
    train_tactile.add_argument(
        "--val-fraction",
        type=float,
        default=tactile_defaults.val_fraction,
        help="share of grasps held out (0-1)",
    )
    train_tactile.add_argument(
        "--seed", type=int, default=tactile_defaults.seed, help="split and init seed"
    )
    train_tactile.add_argument(
        "--threads", type=int, default=tactile_defaults.threads, help="torch CPU threads"
    )
    train_tactile.add_argument(
        "--max-steps",
        type=int,
        default=tactile_defaults.max_steps,
        help="stop each model after this many steps (default: no limit)",
    )
    train_tactile.add_argument("--quiet", action="store_true", help="no progress bar")
    train_tactile.set_defaults(func=_train_tactile)

    eval_defaults = TactileEvalConfig()
    eval_tactile = command(
        "eval-tactile",
        help="the tactile models' errors on objects and grasps they never trained on",
        description="Grasps each object with unseen seeds, pokes it at random and with the "
        "paper's pokes, and compares the learned models with the simulator's truth: depth "
        "(mm), point cloud (mm), displacement (mm, deg), wrench (N, N·mm), contact P/R/F1.",
    )
    eval_tactile.add_argument(
        "--objects",
        default=_joined(eval_defaults.objects),
        help="comma-separated objects (the default: the three test objects)",
    )
    eval_tactile.add_argument(
        "--grasps", type=int, default=eval_defaults.grasps, help="grasps per object"
    )
    eval_tactile.add_argument(
        "--seed", type=int, default=eval_defaults.seed, help="first grasp seed"
    )
    eval_tactile.add_argument(
        "--threads", type=int, default=eval_defaults.threads, help="torch CPU threads"
    )
    eval_tactile.add_argument(
        "--weights",
        default=eval_defaults.weights,
        help="folder of model files (default: the shipped weights)",
    )
    eval_tactile.add_argument(
        "--marker-field",
        choices=MARKER_FIELDS,
        default=eval_defaults.marker_field,
        help="the renderer's true marker fields, or fields tracked from the images",
    )
    eval_tactile.add_argument(
        "--sensor-band",
        default=None,
        help="LOW,HIGH: each grasp's sensors drawn in this band of the sensor variation "
        "(1,1.5: held-out sensors); default: the nominal pad",
    )
    eval_tactile.add_argument("--json", default=None, help="also write the results here")
    eval_tactile.add_argument("--quiet", action="store_true", help="no progress bar")
    eval_tactile.set_defaults(func=_eval_tactile)

    soak = command(
        "soak",
        help="many env episodes in one process: memory, file descriptors, NaNs",
        description="Runs random-action episodes over every built-in object in one process "
        "(oracle tactile inputs, K = 2), then creates and closes envs in a loop, and reports "
        "resident memory, open file descriptors and non-finite observations or rewards.",
    )
    from policies.soak import SoakConfig

    soak_defaults = SoakConfig()
    soak.add_argument(
        "--episodes", type=int, default=soak_defaults.episodes, help="episodes in all"
    )
    soak.add_argument(
        "--cycles", type=int, default=soak_defaults.cycles, help="env create/close cycles"
    )
    soak.add_argument(
        "--seed", type=int, default=soak_defaults.seed, help="seeds the actions and episodes"
    )
    soak.add_argument("--markdown", default=None, help="also write the figures here")
    soak.set_defaults(func=_soak)

    from policies.distributed.scaling import ScalingConfig

    scaling_defaults = ScalingConfig()
    scaling = command(
        "scaling",
        help="the process pool against Ray here (start-up, per-task cost, episodes per "
        "minute), and the size of a big sweep on a cluster",
        description="Measures Ray's start-up and per-task overhead, a small sweep's episodes "
        "per minute with the process pool and with Ray at one and two workers, and one "
        "episode per estimator, then works out the core-hours and cluster hours of a sweep "
        "of --sweep-episodes episodes per estimator. Needs the ray extra.",
    )
    scaling.add_argument(
        "--objects", default=_joined(scaling_defaults.objects), help="the sweep's objects"
    )
    scaling.add_argument(
        "--episodes", type=int, default=scaling_defaults.episodes, help="grasps per object"
    )
    scaling.add_argument(
        "--estimators",
        default=_joined(scaling_defaults.estimators),
        help="estimators timed one episode each, for the sizing",
    )
    scaling.add_argument(
        "--sweep-episodes",
        type=int,
        default=scaling_defaults.sweep_episodes,
        help="episodes per estimator of the sweep to size",
    )
    scaling.add_argument("--json", default=None, help="also write the figures here")
    scaling.add_argument("--markdown", default=None, help="also write the page here")
    scaling.add_argument("--quiet", action="store_true", help="no progress bars")
    scaling.set_defaults(func=_scaling)

    from estimation.tactile.calibration import CalibrationConfig

    calibration_defaults = CalibrationConfig()
    calibrate = command(
        "calibrate-tactile",
        help="fine-tune the tactile models to one sensor from a few dozen presses, and score "
        "them on held-out presses",
        description="Splits the presses (make-tactile-data shards from one sensor) by grasp, "
        "fine-tunes the three models on at most --fit-presses of them and reports the "
        "held-out errors before and after. See estimation/tactile/calibration.py.",
    )
    calibrate.add_argument("--presses", required=True, help="folder of the sensor's presses")
    calibrate.add_argument("--out", required=True, help="folder for the calibrated models")
    calibrate.add_argument(
        "--weights", default=None, help="models to start from (default: the shipped ones)"
    )
    calibrate.add_argument(
        "--fit-presses",
        type=int,
        default=calibration_defaults.presses,
        help="the most presses fitted on",
    )
    calibrate.add_argument(
        "--held-out",
        type=float,
        default=calibration_defaults.held_out_fraction,
        help="share of the grasps held out for the report",
    )
    calibrate.add_argument(
        "--epochs", type=int, default=calibration_defaults.epochs, help="passes per model"
    )
    calibrate.add_argument(
        "--lr-scale",
        type=float,
        default=calibration_defaults.lr_scale,
        help="fine-tuning rate as a fraction of the training rate",
    )
    calibrate.add_argument("--seed", type=int, default=calibration_defaults.seed, help="split seed")
    calibrate.set_defaults(func=_calibrate_tactile)

    robustness = command(
        "robustness",
        help="final ADD, contact error and insertion against sensor noise and variation "
        "levels, as a table and a figure",
        description="Runs the evaluation once per --levels value on the same grasps: for the "
        "oracle source each level multiplies its noise; for the learned source each grasp's "
        "sensor pair is drawn in the band (0, level) of the sensor variation. See "
        "policies/evaluation/robustness.py.",
    )
    _add_run_arguments(robustness)
    robustness.add_argument("--levels", default="0,1,2", help="noise / variation levels")
    robustness.add_argument("--json", default=None, help="also write the figures here")
    robustness.add_argument("--markdown", default=None, help="also write the page here")
    robustness.add_argument("--figure", default=None, help="also write the PNG figure here")
    robustness.add_argument(
        "--results-dir", default=None, help="also write each level's full results JSON here"
    )
    robustness.add_argument("--quiet", action="store_true", help="no progress bars")
    robustness.set_defaults(func=_robustness)

    from policies.evaluation.markers import MarkerEvalConfig

    markers_defaults = MarkerEvalConfig()
    markers = command(
        "track-markers",
        help="the marker tracker against the renderer's truth on the paper's pokes, on "
        "nominal, held-out and twice-varied sensors",
        description="Presses every grasp with the paper's three pokes, tracks both pads' "
        "markers through the images they stream, and compares the tracked fields with the "
        "renderer's. See policies/evaluation/markers.py.",
    )
    markers.add_argument(
        "--objects",
        default=_joined(markers_defaults.objects),
        help="objects, procedural pegs or sets (procedural-test), comma-separated",
    )
    markers.add_argument(
        "--grasps", type=int, default=markers_defaults.grasps, help="grasps per object"
    )
    markers.add_argument("--seed", type=int, default=markers_defaults.seed, help="first seed")
    markers.add_argument(
        "--stream-frames",
        type=int,
        default=markers_defaults.stream_frames,
        help="images a poke streams, the observed one included",
    )
    markers.add_argument(
        "--conditions",
        default=_joined(markers_defaults.conditions),
        help="sensor conditions: nominal, held-out, twice",
    )
    markers.add_argument("--json", default=None, help="also write the figures here")
    markers.add_argument("--markdown", default=None, help="also write the page here")
    markers.add_argument("--quiet", action="store_true", help="no progress bar")
    markers.set_defaults(func=_track_markers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Runs ``tacgraph ARGV``; returns the exit status (2 for a bad request, with a message)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv == ["--version"]:  # at once: the full parser imports every component's config
        print(f"tacgraph {tacgraph_gym.__version__}")
        return 0
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exit_:  # argparse has printed the usage (or --version) and exits
        return exit_.code if isinstance(exit_.code, int) else 2
    args.command_line = shlex.join(["tacgraph", *argv])
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, FileExistsError, RuntimeError) as error:
        print(f"tacgraph {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
