"""The ``tacgraph`` command: one entry point, one subcommand per job.

Each subcommand is a plain function taking parsed arguments, so tests call them directly.
"""

from __future__ import annotations

import argparse
import sys


def _render(args: argparse.Namespace) -> int:
    from tacgraph_gym.render import render_episode

    paths = render_episode(args.object, seed=args.seed, out_dir=args.out)
    print(f"wrote {len(paths)} images to {args.out}")
    for path in paths:
        print(f"  {path}")
    return 0


def _bench(args: argparse.Namespace) -> int:
    from policies.bench import run_benchmark

    run_benchmark(
        objects=_split(args.objects),
        repeats=args.repeats,
        json_path=args.json,
        one_core=not args.all_cores,
    )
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
    bench.set_defaults(func=_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, RuntimeError) as error:
        print(f"tacgraph {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
