"""``tacgraph bench``: how long the hot paths take, median over repeats, on one core.

Rows (this grows with later issues): a grasp (``TactileWorld.reset``, which includes
rendering the t = 0 pads), a poke (``TactileWorld.poke``: approach, settle, observe,
retract), and rendering both pads alone.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from estimation.se3 import invert_pose
from tacgraph_gym.objects import OBJECT_NAMES
from tacgraph_gym.world import PAPER_POKES, TactileWorld, WorldConfig

#: The issue's targets, ms.
TARGETS_MS = {"reset_ms": 200.0, "poke_ms": 100.0, "pads_ms": 20.0}


def machine_description() -> str:
    """CPU model, core count and Python, for the README's figures."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def _pin_to_one_core() -> None:
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})


def bench_object(name: str, repeats: int) -> dict:
    """Median timings for one object over ``repeats`` grasps and their paper pokes."""
    reset_s, poke_s, pads_s = [], [], []
    with TactileWorld(WorldConfig(object=name)) as world:
        world.reset(seed=10_000)  # warm caches (embree BVH, PyBullet shapes)
        for seed in range(repeats):
            start = time.perf_counter()
            frame = world.reset(seed=seed)
            reset_s.append(time.perf_counter() - start)
            for poke in PAPER_POKES:
                start = time.perf_counter()
                frame = world.poke(poke)
                poke_s.append(time.perf_counter() - start)
            gripper_T_object = invert_pose(frame.world_T_gripper) @ frame.truth.world_T_object
            rng = np.random.default_rng(seed)
            for _ in range(5):
                start = time.perf_counter()
                world._pads.render(gripper_T_object, frame.truth.in_hand_T, world.gap_m, rng)
                pads_s.append(time.perf_counter() - start)
    return {
        "object": name,
        "reset_ms": 1e3 * float(np.median(reset_s)),
        "poke_ms": 1e3 * float(np.median(poke_s)),
        "poke_p90_ms": 1e3 * float(np.percentile(poke_s, 90)),
        "pads_ms": 1e3 * float(np.median(pads_s)),
    }


def run_benchmark(
    objects: list[str], repeats: int = 10, json_path: str | None = None, one_core: bool = True
) -> dict:
    """Times every object, prints a table, optionally writes JSON; returns the result."""
    if repeats < 1:
        raise ValueError(f"--repeats must be at least 1, got {repeats}")
    names = list(OBJECT_NAMES) if objects in (["all"], []) else objects
    if one_core:
        _pin_to_one_core()
    rows = [bench_object(name, repeats) for name in tqdm(names, desc="bench", unit="object")]
    overall = {
        key: float(np.median([row[key] for row in rows]))
        for key in ("reset_ms", "poke_ms", "pads_ms")
    }
    result = {
        "machine": machine_description(),
        "date": datetime.date.today().isoformat(),
        "one_core": one_core,
        "repeats": repeats,
        "targets_ms": TARGETS_MS,
        "rows": rows,
        "median_over_objects": overall,
    }
    print(f"{'object':<20}{'grasp ms':>10}{'poke ms':>10}{'poke p90':>10}{'pads ms':>10}")
    for row in rows:
        print(
            f"{row['object']:<20}{row['reset_ms']:>10.1f}{row['poke_ms']:>10.1f}"
            f"{row['poke_p90_ms']:>10.1f}{row['pads_ms']:>10.1f}"
        )
    print(
        f"{'median':<20}{overall['reset_ms']:>10.1f}{overall['poke_ms']:>10.1f}{'':>10}"
        f"{overall['pads_ms']:>10.1f}"
    )
    targets = TARGETS_MS
    print(
        f"targets: grasp <= {targets['reset_ms']:.0f} ms, poke <= {targets['poke_ms']:.0f} ms, "
        f"pads <= {targets['pads_ms']:.0f} ms"
    )
    print(f"machine: {result['machine']}; one core: {one_core}; {result['date']}")
    if json_path:
        path = Path(json_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=2) + "\n")
    return result
