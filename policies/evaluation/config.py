"""What ``tacgraph evaluate`` runs: objects × regimes × estimators × policies × episodes."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Sequence
from dataclasses import InitVar, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from estimation.registry import ESTIMATORS
from estimation.validate import check_choice, check_int, check_positive
from policies.scripted import POLICIES, make_policy
from tacgraph_gym.sim.environment import EnvironmentConfig
from tacgraph_gym.sim.objects import INSERTION_OBJECTS, OBJECT_NAMES
from tacgraph_gym.sim.procedural import is_peg_name, peg_names
from tacgraph_gym.tactile.markers import MARKER_FIELDS, STREAM_FRAMES
from tacgraph_gym.tactile.oracle import OracleNoiseConfig
from tacgraph_gym.tactile.source import TACTILE_SOURCES, default_tactile_source

__all__ = [
    "BEST_FIXED",
    "HINDSIGHT",
    "OBJECT_GROUPS",
    "REGIMES",
    "EvaluationConfig",
    "object_label",
]

if TYPE_CHECKING:
    from tacgraph_gym.sim.world import WorldConfig
    from tacgraph_gym.tactile.sensors import SensorPair
    from tacgraph_gym.tactile.source import TactileSource

T = TypeVar("T")

#: The reference policy that picks each poke knowing its outcome (the ceiling).
HINDSIGHT = "hindsight"
#: The reference that plays every order of the paper's pokes and keeps the best per object.
BEST_FIXED = "best-fixed"

#: The paper's two sensing regimes; ``vision+tactile`` adds the external camera's cloud at t = 0.
REGIMES = ("tactile", "vision+tactile")
#: Names that stand for several objects: the six built-in ones, the four insertion ones, and
#: each set of procedural pegs (:mod:`tacgraph_gym.sim.procedural`).
OBJECT_GROUPS = {
    "all": OBJECT_NAMES,
    "insertion": INSERTION_OBJECTS,
    "procedural-train": peg_names("train"),
    "procedural-test": peg_names("test"),
}


@dataclass(frozen=True)
class EvaluationConfig:
    """What to evaluate; the defaults are the README's main job (plain ``tacgraph evaluate``).

    Lists are stored as tuples; object groups (:data:`OBJECT_GROUPS`) are expanded.

    Attributes:
        objects: Built-in names, procedural peg names (``procedural-test-007``), paths to
            watertight meshes in metres, ``"all"`` (the six), ``"insertion"`` (the four
            insertion objects), ``"procedural-train"`` or ``"procedural-test"`` (every peg of
            that set).
        estimators: Names from :data:`estimation.registry.ESTIMATORS`.
        regimes: Any of :data:`REGIMES`.
        tactile: A tactile source from :data:`tacgraph_gym.tactile.source.TACTILE_SOURCES`;
            default ``learned`` where the trained models are present, else ``oracle``.
        policies: Names from :data:`policies.scripted.POLICIES`, ``hindsight`` (the
            reference that chooses its pokes knowing the outcome,
            :mod:`policies.evaluation.hindsight`), ``best-fixed`` (the best order of the
            paper's pokes per object, :mod:`policies.evaluation.best_fixed`), or
            ``ALGO:PATH`` of a trained model.
        budgets: Poke budgets: each policy stops after at most this many pokes (a policy
            may stop earlier). The paper's protocol is 3.
        clearances_mm: The fixture's total clearance, mm (the paper's is 3).
        episodes: Episodes (grasps) per object and regime.
        seed: Episode i grasps with seed ``seed + i``; non-negative.
        workers: Processes that run episodes in parallel (1: in this process). The results
            do not depend on it.
        oracle_noise: The ``oracle`` source's noise (unused by other sources).
        sensor_band: The ``learned`` source's sensors: None for the default pad on both sides,
            else (low, high) the band each grasp's sensor pair is drawn in
            (:meth:`tacgraph_gym.tactile.sensors.SensorVariation.draw_pair`, seeded by the
            grasp, so every policy of a grasp sees the same pair); the source is given the
            pair's rest images, as a robot calibrates its own sensors.
        marker_field: What the ``learned`` source's marker models read: ``"renderer"`` (the
            true field) or ``"tracked"`` (tracked from the images, three streamed a poke).
        simulate_return: Simulate each poke's move back and the object's return to rest
            (:class:`~tacgraph_gym.sim.world.MotionConfig`); False places it at rest, the
            faster path (``tacgraph agreement`` compares the two).
        rngs_by_policy: Key the tactile source's and the estimator's generators by the
            policy's name too, as runs before they were shared did (a results file without
            the field is read so); False, the default: every policy of a grasp sees the same
            noise and draws (:func:`~policies.evaluation.rngs.episode_rngs`). Runs that
            differ here are not merged.
        check_files: Check that mesh files and trained models exist and load (False: a
            config read back from a results file that another machine made).

    Raises:
        ValueError: For an unknown name (the message lists the valid ones), an empty or
            repeated list entry, or a count out of range.
        FileNotFoundError: For a trained model that does not exist.
    """

    objects: tuple[str, ...] = INSERTION_OBJECTS
    estimators: tuple[str, ...] = ("tacgraph",)
    regimes: tuple[str, ...] = ("tactile",)
    tactile: str = field(default_factory=default_tactile_source)
    policies: tuple[str, ...] = ("scripted", "info-gain")
    budgets: tuple[int, ...] = (3,)
    clearances_mm: tuple[float, ...] = (3.0,)
    episodes: int = 10
    seed: int = 0
    workers: int = 2
    oracle_noise: OracleNoiseConfig = field(default_factory=OracleNoiseConfig)
    sensor_band: tuple[float, float] | None = None
    marker_field: str = "renderer"
    simulate_return: bool = False
    rngs_by_policy: bool = False
    check_files: InitVar[bool] = True

    def __post_init__(self, check_files: bool):
        # Normalising in a frozen dataclass: the checked, expanded tuples replace the input.
        objects: list[str] = []
        for item in _as_tuple("objects", self.objects):
            objects.extend(OBJECT_GROUPS.get(item, (item,)))
        for item in objects if check_files else ():
            _check_object(item)
        _set(self, "objects", _unique("objects", objects, key=object_label))
        _set(self, "estimators", _choices("estimator", self.estimators, ESTIMATORS))
        _set(self, "regimes", _choices("regime", self.regimes, REGIMES))
        policies = _as_tuple("policy", self.policies)
        for name in policies if check_files else ():
            if name not in POLICIES and name not in (HINDSIGHT, BEST_FIXED):
                make_policy(name)  # a trained model: check now that it loads
        _set(self, "policies", _unique("policy", policies))
        budgets = _as_numbers("budgets", self.budgets)
        for budget in budgets:
            check_int("budget", budget, 0)
        _set(self, "budgets", tuple(int(budget) for budget in _unique("budget", budgets)))
        clearances = _as_numbers("clearances_mm", self.clearances_mm)
        for clearance in clearances:
            check_positive("clearance_mm", clearance)
        _set(self, "clearances_mm", tuple(float(c) for c in _unique("clearance", clearances)))
        check_choice("tactile source", self.tactile, TACTILE_SOURCES)
        check_int("episodes", self.episodes, 1)
        check_int("workers", self.workers, 1)
        check_int("seed", self.seed, 0)
        if not isinstance(self.oracle_noise, OracleNoiseConfig):
            raise ValueError("oracle_noise must be an OracleNoiseConfig")
        if self.sensor_band is not None:
            low, high = _as_numbers("sensor_band", self.sensor_band)
            if not 0 <= low <= high:
                raise ValueError(f"sensor_band must be (low, high), 0 <= low <= high, got "
                                 f"{self.sensor_band}")  # fmt: skip
            _set(self, "sensor_band", (float(low), float(high)))
        check_choice("marker_field", self.marker_field, MARKER_FIELDS)
        if self.tactile != "learned" and (
            self.sensor_band is not None or self.marker_field != "renderer"
        ):
            raise ValueError(
                "sensor_band and marker_field describe the learned source's sensors; use them "
                "with tactile='learned' (the oracle's noise is oracle_noise)"
            )

    @classmethod
    def from_json(cls, data: Any) -> EvaluationConfig:
        """The config that a results file's ``"config"`` holds (plain data; files unchecked).

        Raises:
            ValueError: For a dict that is not such a config, naming what is wrong.
        """
        if not isinstance(data, dict):
            raise ValueError(f"an evaluation config is a JSON object, got {type(data).__name__}")
        names = {item.name for item in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown evaluation config fields: {', '.join(unknown)}")
        fields = dict(data)
        # A file from before the field existed ran the simulated return, the only path then.
        fields.setdefault("simulate_return", True)
        # ... and keyed its generators by the policy.
        fields.setdefault("rngs_by_policy", True)
        try:
            if "oracle_noise" in fields:
                fields["oracle_noise"] = OracleNoiseConfig(**fields["oracle_noise"])
            return cls(**fields, check_files=False)
        except TypeError as error:
            raise ValueError(f"not an evaluation config: {error}") from error

    def world_config(
        self,
        object_spec: str,
        regime: str,
        clearance_mm: float = 3.0,
        sensors: SensorPair | None = None,
    ) -> WorldConfig:
        """The world for one object, regime and fixture clearance (mm).

        ``sensors`` (:meth:`sensors`) see it; None: the default pads.
        """
        from tacgraph_gym.sim.world import MotionConfig, WorldConfig  # loads PyBullet

        world = WorldConfig(
            object=object_spec,
            vision=regime == "vision+tactile",
            env=EnvironmentConfig(clearance_m=1e-3 * clearance_mm),
            pad_stream_frames=STREAM_FRAMES if self.marker_field == "tracked" else 1,
            motion=MotionConfig(simulate_return=self.simulate_return),
        )
        if sensors is None:
            return world
        return dataclasses.replace(
            world, pad=sensors.left, right_pad=sensors.right, grasp=sensors.grasp()
        )

    def tactile_source(
        self,
        sensors: SensorPair | None = None,
        rest_rgb: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> TactileSource:
        """The run's tactile source, told an episode's sensors where they are not the default.

        ``sensors`` is :meth:`sensors` of the episode's seed; ``rest_rgb`` the two pads' own
        rest images where they are known (a recording's), for the learned source. Imports no
        simulator.
        """
        from tacgraph_gym.tactile.source import make_tactile_source

        if self.tactile == "oracle":
            return make_tactile_source("oracle", config=self.oracle_noise)
        own = sensors is not None or rest_rgb is not None or self.marker_field != "renderer"
        if self.tactile == "learned" and own:
            from tacgraph_gym.tactile.learned import LearnedSourceConfig

            learned = LearnedSourceConfig(marker_field=self.marker_field)
            if sensors is not None:
                learned = dataclasses.replace(learned, pad=sensors.left, right_pad=sensors.right)
            return make_tactile_source("learned", config=learned, rest_rgb=rest_rgb)
        return make_tactile_source(self.tactile)

    def sensors(self, seed: int) -> SensorPair | None:
        """The sensor pair that sees grasp ``seed`` (None: the default pads)."""
        if self.sensor_band is None:
            return None
        from tacgraph_gym.tactile.sensors import SensorVariation, sensor_rng

        return SensorVariation().draw_pair(sensor_rng(seed), band=self.sensor_band)

    @property
    def protocol(self) -> tuple[int, float]:
        """The (budget, clearance_mm) whose episodes the paper's tables show.

        The paper's (3 pokes, 3 mm) where it was run, else the largest budget and clearance.
        """
        budget = 3 if 3 in self.budgets else max(self.budgets)
        clearance = 3.0 if 3.0 in self.clearances_mm else max(self.clearances_mm)
        return budget, clearance


def object_label(spec: str) -> str:
    """How an object is called in results: its built-in or procedural name, or its file's stem."""
    return spec if spec in OBJECT_NAMES or is_peg_name(spec) else Path(spec).stem


def _set(config: EvaluationConfig, name: str, value: object) -> None:
    object.__setattr__(config, name, value)


def _as_tuple(what: str, items: str | Iterable[str]) -> tuple[str, ...]:
    if isinstance(items, str):
        items = (items,)
    items = tuple(str(item) for item in items)
    if not items:
        raise ValueError(f"no {what} given")
    return items


def _unique(
    what: str, items: Sequence[T], key: Callable[[T], object] = lambda item: item
) -> tuple[T, ...]:
    """``items`` as a tuple, or ValueError for two with the same ``key``."""
    seen: dict[object, T] = {}
    for item in items:
        if key(item) in seen:
            raise ValueError(
                f"{what}: {item!r} is listed twice"
                + (f" (same name as {seen[key(item)]!r})" if seen[key(item)] != item else "")
            )
        seen[key(item)] = item
    return tuple(items)


def _as_numbers(what: str, items: float | Iterable[float]) -> tuple[float, ...]:
    if isinstance(items, int | float):
        items = (items,)
    items = tuple(items)
    if not items:
        raise ValueError(f"no {what} given")
    return items


def _choices(what: str, items: str | Iterable[str], valid: Iterable[str]) -> tuple[str, ...]:
    items = _as_tuple(what, items)
    for item in items:
        check_choice(what, item, valid)
    return _unique(what, items)


def _check_object(spec: str) -> None:
    if spec in OBJECT_NAMES or is_peg_name(spec) or Path(spec).is_file():
        return
    groups = ", ".join(f'"{group}"' for group in OBJECT_GROUPS)
    raise ValueError(
        f"unknown object {spec!r}: not one of {', '.join(OBJECT_NAMES)}, {groups}, "
        "a procedural peg (procedural-train-NNN, procedural-test-NNN), "
        "nor an existing mesh file"
    )
