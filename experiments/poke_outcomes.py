r"""Which single poke inserts, per grasp, and could a policy have known it? A notebook tool.

Not part of the package: the script behind the entry "Which poke matters, and can a policy
know?" in ``docs/experiments.md``. Three steps, each writing or reading JSON lines:

    python experiments/poke_outcomes.py collect --objects insertion --seeds 600:640 --out o.jsonl
    python experiments/poke_outcomes.py redraw --objects rectangle --seeds 600:640 --poke 4 \\
        --draws 7 --out r.jsonl
    python experiments/poke_outcomes.py redraw --objects rectangle --seeds 600:640 --poke 4 \\
        --draws 7 --rescue o.jsonl --out rescue.jsonl
    python experiments/poke_outcomes.py analyse o.jsonl --redraws r.jsonl

``collect`` plays each grasp with no poke and with each of the seven canonical pokes alone
(the hindsight search's episodes at budget 1, same seeds and generators), recording the
outcome and the t = 0 particles. ``redraw`` plays one poke with other sensor and estimator
draws. ``analyse`` prints the per-poke successes, the hindsight and random references, two
particle-based choice rules scored offline, and how often the truth is near a particle.
"""

from __future__ import annotations

import argparse
import collections
import json
from concurrent.futures import ProcessPoolExecutor

import numpy as np

INSERTION = ("cylinder", "rectangle", "quarter_cylinder", "wrench")


def _play(args: tuple[str, int, int, str]) -> dict:
    """One episode: grasp ``seed`` of ``obj``, poke ``index`` (-1: none), insert."""
    obj, seed, index, draw = args
    from estimation.registry import ESTIMATORS
    from policies.evaluation.config import EvaluationConfig
    from policies.evaluation.hindsight import CANDIDATES
    from policies.evaluation.runner import episode_rngs
    from tacgraph_gym.envs.episode import EpisodeRunner
    from tacgraph_gym.sim.world import TactileWorld
    from tacgraph_gym.tactile.source import make_tactile_source

    config = EvaluationConfig(objects=(obj,), tactile="learned")
    tactile_rng, estimator_rng = episode_rngs(seed, obj, "tacgraph", "tactile", "learned", draw)
    estimator = ESTIMATORS["tacgraph"].build("tacgraph")
    with TactileWorld(config.world_config(obj, "tactile", 3.0)) as world:
        runner = EpisodeRunner(world, make_tactile_source("learned"), estimator)
        first = step = runner.reset(seed, tactile_rng, estimator_rng)
        if index >= 0:
            step = runner.poke(CANDIDATES[index])
        inserted = runner.insert().success
    record = {
        "object": obj, "seed": seed, "poke": index, "draw": draw, "inserted": bool(inserted),
        "add_mm": step.errors.add_mm,
        "truth": step.frame.truth.gripper_T_object_rest.tolist(),
        "estimate": step.estimate.gripper_T_object_rest.tolist(),
    }  # fmt: skip
    if index == -1:
        record["particles"] = [
            (p.gripper_T_object_rest.tolist(), p.weight) for p in first.estimate.particles
        ]
    return record


def _run(tasks: list[tuple[str, int, int, str]], out: str, workers: int) -> None:
    with ProcessPoolExecutor(workers) as pool, open(out, "w") as file:
        for record in pool.map(_play, tasks):
            file.write(json.dumps(record) + "\n")
            file.flush()


def _seeds(text: str) -> range:
    start, stop = (int(part) for part in text.split(":"))
    return range(start, stop)


def _objects(text: str) -> tuple[str, ...]:
    return INSERTION if text == "insertion" else tuple(text.split(","))


def _analyse(path: str, redraws: str | None) -> None:
    from estimation.interface import Estimate, Particle, Scene
    from policies.evaluation.config import EvaluationConfig
    from policies.evaluation.hindsight import CANDIDATES
    from policies.expected_success import ExpectedSuccessPolicy, tip_errors_m
    from policies.info_gain import InfoGainConfig, InfoGainPolicy
    from tacgraph_gym.sim.world import TactileWorld

    grasps: dict = collections.defaultdict(dict)
    with open(path) as file:
        for line in file:
            record = json.loads(line)
            grasps[(record["object"], record["seed"])][record["poke"]] = record
    grasps = {key: value for key, value in grasps.items() if len(value) == len(CANDIDATES) + 1}
    names = ["random", *(f"poke {i}" for i in range(len(CANDIDATES))), "info-gain", "expected",
             "hindsight"]  # fmt: skip
    tally: dict = collections.Counter()
    count: dict = collections.Counter()
    covered: dict = collections.Counter()
    info_gain = InfoGainPolicy(InfoGainConfig(candidates=CANDIDATES))
    expected_success = ExpectedSuccessPolicy()
    scenes: dict = {}
    for (obj, _), episodes in sorted(grasps.items()):
        if obj not in scenes:
            with TactileWorld(
                EvaluationConfig(objects=(obj,)).world_config(obj, "tactile", 3.0)
            ) as w:
                scenes[obj] = Scene(object_mesh=w.object.mesh, environment_mesh=w.environment.mesh)
        info_gain.reset(scenes[obj])
        expected_success.reset(scenes[obj])
        inserted = np.array([episodes[i]["inserted"] for i in range(len(CANDIDATES))])
        particles = tuple(
            Particle(gripper_T_object_rest=np.array(pose), cost=0.0, weight=weight)
            for pose, weight in episodes[-1]["particles"]
        )
        estimate = Estimate(particles[0].gripper_T_object_rest, np.eye(4), None, None, None,
                            particles=particles)  # fmt: skip
        rest, _ = info_gain.scored_particles(estimate)
        truth = np.array(episodes[-1]["truth"])[None]
        lateral, _ = tip_errors_m(expected_success._tips, expected_success._symmetries, rest, truth)
        covered[obj] += bool((lateral[:, 0] < expected_success.config.lateral_tolerance_m).any())
        expected, _ = expected_success.scores(estimate)
        choices = {f"poke {i}": i for i in range(len(CANDIDATES))}
        choices["info-gain"] = int(np.argmax(info_gain.disagreements(estimate)))
        choices["expected"] = int(np.argmax(expected))
        for name, choice in choices.items():
            tally[(obj, name)] += inserted[choice]
        tally[(obj, "random")] += inserted.mean()
        tally[(obj, "hindsight")] += inserted.max()
        count[obj] += 1
    print("| object | " + " | ".join(names) + " | truth near a particle |")
    print("|---" * (len(names) + 2) + "|")
    for obj in sorted(count):
        cells = " | ".join(f"{tally[(obj, name)]:.1f}" for name in names)
        print(f"| {obj} | {cells} | {covered[obj]} / {count[obj]} |")
    total = " | ".join(f"{sum(tally[(o, name)] for o in count):.1f}" for name in names)
    print(f"| all ({sum(count.values())} grasps) | {total} | {sum(covered.values())} |")
    if redraws:
        outcomes = collections.defaultdict(list)
        with open(redraws) as file:
            for line in file:
                record = json.loads(line)
                outcomes[(record["object"], record["seed"], record["poke"])].append(
                    record["inserted"]
                )
        for (obj, seed, poke), results in sorted(outcomes.items()):
            others = [i for i in range(len(CANDIDATES)) if grasps[(obj, seed)][i]["inserted"]]
            print(f"{obj} {seed}: poke {poke} inserts on {sum(results)} of {len(results)} "
                  f"draws; alone, pokes {others} inserted")  # fmt: skip


def main() -> None:
    """The command line (the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    collect = commands.add_parser("collect")
    redraw = commands.add_parser("redraw")
    for command in (collect, redraw):
        command.add_argument("--objects", default="insertion")
        command.add_argument("--seeds", required=True, help="first:stop")
        command.add_argument("--out", required=True)
        command.add_argument("--workers", type=int, default=2)
    redraw.add_argument("--poke", type=int, required=True)
    redraw.add_argument("--draws", type=int, default=7)
    redraw.add_argument(
        "--rescue",
        default=None,
        help="a collect file: on the grasps where --poke failed and another poke inserted, "
        "redraw that one instead",
    )
    analyse = commands.add_parser("analyse")
    analyse.add_argument("outcomes")
    analyse.add_argument("--redraws", default=None)
    args = parser.parse_args()
    if args.command == "analyse":
        _analyse(args.outcomes, args.redraws)
        return
    seeds, objects = _seeds(args.seeds), _objects(args.objects)
    if args.command == "collect":
        tasks = [(o, s, i, "hindsight") for s in seeds for o in objects for i in range(-1, 7)]
    else:
        grasps = [(o, s, args.poke) for s in seeds for o in objects]
        if args.rescue:
            inserted: dict = collections.defaultdict(dict)
            with open(args.rescue) as file:
                for line in file:
                    r = json.loads(line)
                    inserted[(r["object"], r["seed"])][r["poke"]] = r["inserted"]
            grasps = [
                (o, s, next(i for i in range(7) if inserted[(o, s)][i]))
                for o, s, poke in grasps
                if not inserted[(o, s)][poke] and any(inserted[(o, s)][i] for i in range(7))
            ]
        tasks = [(o, s, p, f"redraw{d}") for o, s, p in grasps for d in range(args.draws)]
    _run(tasks, args.out, args.workers)


if __name__ == "__main__":
    main()
