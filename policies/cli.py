"""The ``tacgraph`` command: one entry point, one subcommand per job.

Each subcommand is a plain function taking parsed arguments, so tests call them directly.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _render(args: argparse.Namespace) -> int:
    from tacgraph_gym.sim.render import render_episode

    paths = render_episode(args.object, seed=args.seed, out_dir=args.out)
    print(f"wrote {len(paths)} images to {args.out}")
    for path in paths:
        print(f"  {path}")
    return 0


def _bench(args: argparse.Namespace) -> int:
    from policies.bench import run_benchmark

    estimators = [] if args.estimators == "none" else _split(args.estimators)
    run_benchmark(
        objects=_split(args.objects),
        repeats=args.repeats,
        json_path=args.json,
        one_core=not args.all_cores,
        estimators=estimators,
        particles=tuple(int(k) for k in _split(args.particles)),
        steps=tuple(int(t) for t in _split(args.steps)),
    )
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from policies.evaluation.runner import EvaluationConfig, run_evaluation

    config = EvaluationConfig(
        objects=tuple(_split(args.objects)),
        estimators=tuple(_split(args.estimators)),
        regimes=tuple(_split(args.regimes)),
        **({"tactile": args.tactile} if args.tactile else {}),  # default: EvaluationConfig's
        policies=tuple(_split(args.policies)),
        episodes=args.episodes,
        seed=args.seed,
        workers=args.workers,
    )
    outputs = [Path(path) for path in (args.json, args.markdown) if path]
    for path in outputs:  # fail before the run, not after it
        path.parent.mkdir(parents=True, exist_ok=True)
    result = run_evaluation(config)
    report = result.markdown()
    print(report)
    if args.json:
        Path(args.json).write_text(json.dumps(result.to_json(), indent=1) + "\n")
    if args.markdown:
        Path(args.markdown).write_text(report)
    for path in outputs:
        print(f"wrote {path}")
    return 0


def _train(args: argparse.Namespace) -> int:
    from policies.train import TrainConfig, train

    config = TrainConfig(
        algo=args.algo,
        timesteps=args.timesteps,
        n_envs=args.n_envs,
        out=args.out,
        seed=args.seed,
        objects=args.object,
        particles=args.particles,
        checkpoint_every=args.checkpoint_every,
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
        n_steps=args.n_steps,
    )
    train(config, resume=args.resume)
    print(f"wrote {args.out}/model.zip, checkpoints/, tb/ (tensorboard --logdir {args.out}/tb)")
    return 0


def _make_tactile_data(args: argparse.Namespace) -> int:
    from tacgraph_gym.tactile.data import TactileDataConfig, make_tactile_data

    config = TactileDataConfig(
        objects=tuple(_split(args.objects)),
        samples=args.samples,
        seed=args.seed,
        shard_size=args.shard_size,
        pokes_per_grasp=args.pokes_per_grasp,
        deltas_per_grasp=args.deltas_per_grasp,
        end_in_pad_probability=args.end_in_pad,
    )
    paths = make_tactile_data(config, Path(args.out), progress=not args.quiet)
    print(f"wrote {len(paths)} shards ({config.samples} samples) to {args.out}")
    return 0


def _train_tactile(args: argparse.Namespace) -> int:
    from estimation.tactile.training import TactileTrainConfig, train_tactile

    config = TactileTrainConfig(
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
    folders = [Path(folder) for folder in _split(args.data)]
    summary = train_tactile(folders, Path(args.out), config, progress=not args.quiet)
    print(json.dumps(summary, indent=1))
    print(f"wrote the weights, logs (*.csv) and summary.json to {args.out}")
    return 0


def _eval_tactile(args: argparse.Namespace) -> int:
    from policies.evaluation.tactile import TactileEvalConfig, evaluate_tactile

    config = TactileEvalConfig(
        objects=tuple(_split(args.objects)),
        grasps=args.grasps,
        seed=args.seed,
        threads=args.threads,
        weights=args.weights,
    )
    result = evaluate_tactile(config, progress=not args.quiet)
    print(json.dumps(result, indent=1))
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {path}")
    return 0


def _split(text: str) -> list[str]:
    return [item.strip() for item in text.split(",") if item.strip()]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tacgraph",
        description="TacGraph-Gym: tactile peg insertion with the TacGraph estimator in the loop.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    render = commands.add_parser(
        "render",
        help="write PNGs of the scene, both pads (RGB, depth, markers) at rest and per paper poke",
    )
    render.add_argument(
        "--object", default="wrench", help="built-in object name or path to a mesh (metres)"
    )
    render.add_argument("--seed", type=int, default=0, help="grasp seed (default 0)")
    render.add_argument("--out", default="render", help="output folder (default ./render)")
    render.set_defaults(func=_render)

    bench = commands.add_parser(
        "bench", help="time a grasp, a poke and rendering both pads (median, one core)"
    )
    bench.add_argument(
        "--objects", default="all", help='comma-separated object names, or "all" (default)'
    )
    bench.add_argument("--repeats", type=int, default=10, help="grasps per object (default 10)")
    bench.add_argument("--json", default=None, help="also write the figures to this JSON file")
    bench.add_argument(
        "--all-cores", action="store_true", help="do not pin the process to one core"
    )
    bench.add_argument(
        "--estimators",
        default="tacgraph",
        help='estimators whose update time to measure (comma-separated), or "none"',
    )
    bench.add_argument(
        "--particles",
        default="1,4,16,64",
        help="particle counts K of TacGraph's rows (the baselines keep their own settings)",
    )
    bench.add_argument(
        "--steps",
        default="1,3,10,30",
        help="steps T of the estimator rows (each the median over updates T-2..T+2)",
    )
    bench.set_defaults(func=_bench)

    evaluate = commands.add_parser(
        "evaluate",
        help="the paper's protocol (grasp, three pokes, insertion): Tables I-IV per estimator",
        description="Runs the paper's estimation and insertion protocol (section VI) and prints "
        "its Tables I-IV beside the paper's real-robot figures. Lists are comma-separated.",
    )
    evaluate.add_argument(
        "--objects",
        default="insertion",
        help='object names, mesh paths (metres), "all" (the six) or "insertion" (the four; '
        "default)",
    )
    evaluate.add_argument(
        "--estimators", default="tacgraph", help="estimator names (default tacgraph)"
    )
    evaluate.add_argument(
        "--regimes",
        default="tactile",
        help="tactile and/or vision+tactile (default tactile)",
    )
    evaluate.add_argument(
        "--tactile",
        default=None,
        help="tactile source: learned (the trained models; the default where they are "
        "present) or oracle (the truth with the learned models' measured noise)",
    )
    evaluate.add_argument(
        "--policies",
        default="scripted,info-gain",
        help="scripted, random, info-gain, or ALGO:PATH of a trained model "
        "(default scripted,info-gain)",
    )
    evaluate.add_argument(
        "--episodes", type=int, default=10, help="grasps per object and regime (default 10)"
    )
    evaluate.add_argument(
        "--seed", type=int, default=0, help="episode i grasps with seed S + i (default 0)"
    )
    evaluate.add_argument("--workers", type=int, default=2, help="parallel processes (default 2)")
    evaluate.add_argument("--json", default=None, help="write every episode and step here")
    evaluate.add_argument("--markdown", default=None, help="write the tables here")
    evaluate.set_defaults(func=_evaluate)
    train = commands.add_parser(
        "train", help="train a Stable-Baselines3 policy on TacGraph/PegInsertion (resumable)"
    )
    train.add_argument("--algo", default="ppo", help="ppo, a2c, sac, td3, ddpg or dqn")
    train.add_argument("--timesteps", type=int, default=20_000, help="total env steps")
    train.add_argument("--n-envs", type=int, default=2, help="parallel envs (processes)")
    train.add_argument("--out", default="runs/ppo", help="output folder")
    train.add_argument("--seed", type=int, default=0, help="seed of envs and algorithm")
    train.add_argument("--object", default="wrench", help="object name or mesh path")
    train.add_argument("--particles", type=int, default=4, help="TacGraph particles in the env")
    train.add_argument("--checkpoint-every", type=int, default=1_000, help="steps per checkpoint")
    train.add_argument("--eval-every", type=int, default=1_000, help="steps per evaluation")
    train.add_argument("--eval-episodes", type=int, default=5, help="episodes per evaluation")
    train.add_argument("--n-steps", type=int, default=None, help="on-policy rollout length")
    train.add_argument(
        "--resume", action="store_true", help="continue from the newest checkpoint in --out"
    )
    train.set_defaults(func=_train)

    data = commands.add_parser(
        "make-tactile-data",
        help="labelled pad readings (random grasps, pokes, delta motions) for the tactile models",
        description="Generates the tactile models' training data as the paper collected it "
        "(section V-B), in resumable, seeded shards. See tacgraph_gym/tactile_data.py.",
    )
    data.add_argument(
        "--objects",
        default="cylinder,rectangle,quarter_cylinder",
        help="comma-separated objects to grasp (default: the three train objects)",
    )
    data.add_argument("--samples", type=int, default=6000, help="total samples (default 6000)")
    data.add_argument("--out", required=True, help="output folder (rerun to resume)")
    data.add_argument("--seed", type=int, default=0, help="data set seed (default 0)")
    data.add_argument("--shard-size", type=int, default=240, help="samples per shard file")
    data.add_argument("--pokes-per-grasp", type=int, default=2, help="random pokes per grasp")
    data.add_argument(
        "--deltas-per-grasp", type=int, default=3, help="random delta motions per grasp"
    )
    data.add_argument(
        "--end-in-pad",
        type=float,
        default=0.0,
        help="share of delta motions with the grasp slid so an object end lies in the pads",
    )
    data.add_argument("--quiet", action="store_true", help="no progress bar")
    data.set_defaults(func=_make_tactile_data)

    train_tactile = commands.add_parser(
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
        "--out", required=True, help="output folder (estimation/weights to ship the models)"
    )
    train_tactile.add_argument(
        "--depth-epochs", type=int, default=12, help="most epochs of the depth model (default 12)"
    )
    train_tactile.add_argument(
        "--marker-epochs",
        type=int,
        default=60,
        help="most epochs of the displacement and wrench models, each (default 60)",
    )
    train_tactile.add_argument(
        "--marker-weight-decay",
        type=float,
        default=0.3,
        help="AdamW weight decay of the displacement and wrench models (default 0.3)",
    )
    train_tactile.add_argument(
        "--patience", type=int, default=6, help="stop after this many epochs without progress"
    )
    train_tactile.add_argument("--batch-size", type=int, default=32, help="samples per step")
    train_tactile.add_argument(
        "--val-fraction", type=float, default=0.15, help="share of grasps held out (0-1)"
    )
    train_tactile.add_argument("--seed", type=int, default=0, help="split and init seed")
    train_tactile.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    train_tactile.add_argument(
        "--max-steps", type=int, default=None, help="stop each model after this many steps"
    )
    train_tactile.add_argument("--quiet", action="store_true", help="no progress bar")
    train_tactile.set_defaults(func=_train_tactile)

    eval_tactile = commands.add_parser(
        "eval-tactile",
        help="the tactile models' errors on objects and grasps they never trained on",
        description="Grasps each object with unseen seeds, pokes it at random and with the "
        "paper's pokes, and compares the learned models with the simulator's truth: depth "
        "(mm), point cloud (mm), displacement (mm, deg), wrench (N, N·mm), contact P/R/F1.",
    )
    eval_tactile.add_argument(
        "--objects",
        default="slanted_rectangle,wrench,screwdriver",
        help="comma-separated objects (default: the three test objects)",
    )
    eval_tactile.add_argument("--grasps", type=int, default=20, help="grasps per object")
    eval_tactile.add_argument(
        "--seed", type=int, default=1_000_000, help="first grasp seed (default 1000000)"
    )
    eval_tactile.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    eval_tactile.add_argument(
        "--weights", default=None, help="folder of model files (default: the shipped weights)"
    )
    eval_tactile.add_argument("--json", default=None, help="also write the results here")
    eval_tactile.add_argument("--quiet", action="store_true", help="no progress bar")
    eval_tactile.set_defaults(func=_eval_tactile)
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exit_:  # argparse has printed the usage and the message
        return exit_.code if isinstance(exit_.code, int) else 2
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, RuntimeError) as error:
        print(f"tacgraph {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
