"""Behaviour cloning from hindsight demonstrations: where the learned active-touch policy starts.

**Demonstrations.** For each grasp of the training objects the hindsight search
(:func:`policies.evaluation.hindsight.greedy_search`) runs in the discrete env
(``TacGraph/PegInsertionDiscrete-v0``), trying the seven canonical pokes and keeping, at each
budget, the sequence whose insertion turns out best (a success, then the lower final ADD).
Each decision along the best sequence of each budget b becomes an example: the env's
observation after k pokes, with ``pokes_left`` = b − k, labelled with the next poke's action
or, where the sequence stops before the budget, with the insert action. The search uses the
simulator's truth; the policy learns to act without it.

**Training.** SB3's ``MultiInputPolicy`` (an actor-critic, so that PPO can fine-tune it:
``tacgraph train --algo ppo --discrete --init PATH``) fitted by cross-entropy on the labels,
full-batch Adam, a fifth of the grasps held out for validation. The model is saved as a PPO
zip, so ``--policies ppo:PATH`` evaluates it.
"""

from __future__ import annotations

import contextlib
import functools
import json
from collections.abc import Generator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from tqdm import tqdm

from estimation.validate import check_positive_int
from policies.evaluation.hindsight import greedy_search
from tacgraph_gym.sim.poke_catalogue import CANONICAL_POKES

if TYPE_CHECKING:
    from stable_baselines3 import PPO

    from policies.distributed.tasks import Backend

__all__ = [
    "COMMIT_ACTION",
    "Demonstrations",
    "ImitationConfig",
    "behaviour_cloning",
    "collect_demonstrations",
    "demonstrate",
    "train_imitation",
]

#: The discrete env's insert action.
COMMIT_ACTION = len(CANONICAL_POKES)
#: The default training objects: the paper's three training objects and the procedural
#: training set (each reset draws one peg), in turn. The paper's test objects and the
#: procedural test set are never among them.
TRAINING_OBJECTS = ("cylinder", "rectangle", "quarter_cylinder", "procedural-train")


@dataclass(frozen=True)
class ImitationConfig:
    """One behaviour-cloning run.

    Attributes:
        objects: The env objects the grasps cycle through (names, or a set such as
            ``procedural-train``).
        grasps: Demonstration grasps in all.
        seed: Grasp i is the env's ``reset(seed=seed + i)``; also seeds the network.
        budgets: The budgets demonstrated (the env's ``max_pokes`` is the largest).
        particles: TacGraph's K inside the env.
        epochs: Full-batch Adam steps.
        learning_rate: Adam's step size.
        hidden: Widths of the policy's hidden layers.

    Raises:
        ValueError: For a count that is not a positive integer, or no objects or budgets.
    """

    objects: tuple[str, ...] = TRAINING_OBJECTS
    grasps: int = 60
    seed: int = 100_000
    budgets: tuple[int, ...] = (1, 2, 3)
    particles: int = 4
    epochs: int = 300
    learning_rate: float = 3e-3
    hidden: tuple[int, ...] = (64, 64)

    def __post_init__(self):
        for name in ("objects", "budgets", "hidden"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
            if not getattr(self, name):
                raise ValueError(f"{name}: give at least one")
        for name in ("grasps", "epochs", "particles"):
            check_positive_int(name, getattr(self, name))
        for value in (*self.budgets, *self.hidden):
            check_positive_int("budgets and hidden widths", value)
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be positive, got {self.learning_rate}")

    @property
    def max_budget(self) -> int:
        """The env's ``max_pokes``."""
        return max(self.budgets)


@dataclass(frozen=True)
class Demonstrations:
    """Labelled decisions.

    Attributes:
        observations: key -> (N, ...) float32, the env's observations.
        actions: (N,) the teacher's discrete actions.
        grasps: (N,) the grasp index each example comes from.
        budgets: (N,) the budget of the demonstration it belongs to.
        inserted: (G,) whether each grasp's best sequence at the largest budget inserted.
    """

    observations: dict[str, np.ndarray]
    actions: np.ndarray
    grasps: np.ndarray
    budgets: np.ndarray
    inserted: np.ndarray

    def save(self, path: str | Path) -> None:
        """Writes an ``.npz`` (plain arrays: loading it runs no code)."""
        arrays: dict[str, Any] = {f"obs.{key}": value for key, value in self.observations.items()}
        arrays |= {"actions": self.actions, "grasps": self.grasps, "budgets": self.budgets,
                   "inserted": self.inserted}  # fmt: skip
        np.savez_compressed(path, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> Demonstrations:
        """Reads what :meth:`save` wrote (``allow_pickle=False``)."""
        with np.load(path, allow_pickle=False) as data:
            observations = {k[4:]: data[k] for k in data.files if k.startswith("obs.")}
            return cls(observations, data["actions"], data["grasps"], data["budgets"],
                       data["inserted"])  # fmt: skip


class _Decision(NamedTuple):
    """One labelled decision: the observation, the teacher's action, its grasp and budget."""

    observation: dict[str, np.ndarray]
    action: int
    grasp: int
    budget: int


def _make_env(object_spec: str, config: ImitationConfig):
    """The discrete env as training makes it (:func:`policies.train.env_kwargs`)."""
    import gymnasium as gym

    from policies.train import TrainConfig, env_kwargs

    kwargs = env_kwargs(TrainConfig(object=object_spec, particles=config.particles))
    return gym.make("TacGraph/PegInsertionDiscrete-v0", max_pokes=config.max_budget, **kwargs)


def _play(env, seed: int, actions: Sequence[int]) -> tuple[list[dict], dict]:
    """Replays one grasp: the observations before each action, then the final info."""
    observation, _ = env.reset(seed=seed)
    observations = [observation]
    for action in (*actions, COMMIT_ACTION):
        observation, _, terminated, _, info = env.step(action)
        if terminated:
            return observations, info
        observations.append(observation)
    raise RuntimeError("the env did not end the episode at the insert action")


def demonstrate(config: ImitationConfig, grasp: int) -> tuple[list[_Decision], bool]:
    """The hindsight search on grasp ``grasp``, in an env of its own.

    Returns:
        The labelled decisions along every budget's best sequence, and whether the best
        sequence at the largest budget inserted.
    """
    env = _make_env(config.objects[grasp % len(config.objects)], config)
    seed = config.seed + grasp
    try:

        def outcome(actions: tuple[int, ...]) -> tuple[bool, float]:
            _, info = _play(env, seed, actions)
            return bool(info["is_success"]), -float(info["add_mm"])

        found = greedy_search(
            outcome, config.budgets, range(COMMIT_ACTION), key=lambda result: result
        )
        # Every budget's best sequence is a prefix of the greedy chain: one replay of the
        # longest gives the observations of them all.
        longest = max((sequence for sequence, _ in found.values()), key=len)
        seen, _ = _play(env, seed, longest)
    finally:
        env.close()
    rows = []
    for budget, (sequence, _) in found.items():
        assert sequence == longest[: len(sequence)]
        for k in range(min(len(sequence) + 1, budget)):
            action = sequence[k] if k < len(sequence) else COMMIT_ACTION
            rows.append(_Decision(seen[k], action, grasp, budget))
    return rows, bool(found[config.max_budget][1][0])


def collect_demonstrations(
    config: ImitationConfig, progress: bool = True, backend: Backend | None = None
) -> Demonstrations:
    """Runs the hindsight search on ``config.grasps`` grasps and labels their decisions.

    Args:
        config: The demonstrations to collect.
        progress: Show a tqdm bar over grasps.
        backend: Where the grasps run, one task each (:class:`Backend`, e.g. Ray); None: one
            after another here. The demonstrations do not depend on it.
    """
    grasps = list(range(config.grasps))
    search = functools.partial(demonstrate, config)
    finished: dict[int, tuple[list[_Decision], bool]] = {}
    with tqdm(total=len(grasps), desc="demonstrations", disable=not progress) as bar:
        results: Generator[tuple[int, tuple[list[_Decision], bool]], None, None]
        if backend is None:
            results = ((grasp, search(grasp)) for grasp in grasps)
        else:
            results = backend.map(search, grasps)
        with contextlib.closing(results):  # an error here cancels the grasps under way
            for grasp, result in results:
                finished[grasp] = result
                bar.update()
    rows = [row for grasp in grasps for row in finished[grasp][0]]
    inserted = [finished[grasp][1] for grasp in grasps]
    keys = list(rows[0].observation)
    observations = {key: np.stack([row.observation[key] for row in rows]) for key in keys}
    # The decision's own budget, not the env's (the env's max_pokes is the largest budget).
    used = observations["pokes_used"][:, 0]
    budgets = np.array([row.budget for row in rows])
    observations["pokes_left"] = (budgets - used)[:, None].astype(np.float32)
    return Demonstrations(
        observations,
        np.array([row.action for row in rows]),
        np.array([row.grasp for row in rows]),
        budgets,
        np.array(inserted),
    )


def behaviour_cloning(
    demonstrations: Demonstrations, config: ImitationConfig, env: Any
) -> tuple[PPO, dict[str, list[float]]]:
    """Fits a PPO ``MultiInputPolicy`` to the demonstrations by cross-entropy.

    Args:
        demonstrations: The labelled decisions.
        config: Epochs, step size, widths and seed.
        env: An env with the demonstrations' spaces (the discrete env).

    Returns:
        The model, and its curve: ``train_accuracy``, ``validation_accuracy`` and
        ``train_loss`` per epoch (validation: the grasps whose index is 4 mod 5).
    """
    import torch
    from stable_baselines3 import PPO

    model = PPO(
        "MultiInputPolicy", env, seed=config.seed, verbose=0, device="cpu",
        policy_kwargs={"net_arch": list(config.hidden)},
    )  # fmt: skip
    policy = model.policy
    held_out = demonstrations.grasps % 5 == 4
    if held_out.all() or not held_out.any():
        held_out = np.zeros(len(held_out), bool)
    tensors = {
        key: torch.as_tensor(value, dtype=torch.float32)
        for key, value in demonstrations.observations.items()
    }
    actions = torch.as_tensor(demonstrations.actions, dtype=torch.long)
    train_index = torch.as_tensor(np.flatnonzero(~held_out))
    valid_index = torch.as_tensor(np.flatnonzero(held_out))
    optimizer = torch.optim.Adam(policy.parameters(), lr=config.learning_rate)
    curve: dict[str, list[float]] = {"train_loss": [], "train_accuracy": [],
                                     "validation_accuracy": []}  # fmt: skip
    policy.set_training_mode(True)

    def accuracy(index: torch.Tensor) -> float:
        if len(index) == 0:
            return float("nan")
        with torch.no_grad():
            batch = {key: value[index] for key, value in tensors.items()}
            logits = policy.get_distribution(batch).distribution.logits  # type: ignore[union-attr]
            chosen = logits.argmax(dim=1)
            return float((chosen == actions[index]).float().mean())

    for _ in range(config.epochs):
        batch = {key: value[train_index] for key, value in tensors.items()}
        loss = -policy.get_distribution(batch).log_prob(actions[train_index]).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        curve["train_loss"].append(loss.item())
        curve["train_accuracy"].append(accuracy(train_index))
        curve["validation_accuracy"].append(accuracy(valid_index))
    policy.set_training_mode(False)
    return model, curve


def train_imitation(
    config: ImitationConfig,
    out: str | Path,
    progress: bool = True,
    backend: Backend | None = None,
) -> dict[str, Any]:
    """Collects demonstrations (or reuses ``out/demonstrations.npz``), clones, and saves.

    The demonstrations' grasps run on ``backend`` (:func:`collect_demonstrations`).

    Writes ``demonstrations.npz``, ``model.zip`` (a PPO zip), ``config.json`` and
    ``learning_curve.png`` (accuracy and loss against epochs) into ``out``.

    Returns:
        A summary: examples, grasps, the teacher's insertions, final accuracies, paths.

    Raises:
        RuntimeError: Without stable-baselines3 (the ``train`` extra), before any work.
    """
    from policies.train import import_sb3

    import_sb3()  # fails before the demonstrations, with the command that installs it
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data_path = out / "demonstrations.npz"
    config_path = out / "config.json"
    saved = json.loads(config_path.read_text()) if config_path.exists() else None
    if data_path.exists() and saved == _jsonable(config):
        demonstrations = Demonstrations.load(data_path)  # the same run's data: resume
    else:
        demonstrations = collect_demonstrations(config, progress, backend)
        demonstrations.save(data_path)
        config_path.write_text(json.dumps(_jsonable(config), indent=2) + "\n")
    env = _make_env(config.objects[0], config)
    try:
        model, curve = behaviour_cloning(demonstrations, config, env)
    finally:
        env.close()
    model.save(out / "model.zip")
    (out / "curve.json").write_text(json.dumps(curve) + "\n")
    _plot_curve(curve, out / "learning_curve.png", len(demonstrations.actions))
    return {
        "examples": int(len(demonstrations.actions)),
        "grasps": int(config.grasps),
        "teacher_inserted": int(demonstrations.inserted.sum()),
        "train_accuracy": curve["train_accuracy"][-1],
        "validation_accuracy": curve["validation_accuracy"][-1],
        "model": str(out / "model.zip"),
    }


def _jsonable(config: ImitationConfig) -> dict[str, Any]:
    return json.loads(json.dumps(asdict(config)))


def _plot_curve(curve: dict[str, list[float]], path: Path, examples: int) -> None:
    from matplotlib.figure import Figure

    figure = Figure(figsize=(6, 3.4), constrained_layout=True)
    axis = figure.subplots()
    epochs = np.arange(1, len(curve["train_loss"]) + 1)
    axis.plot(epochs, curve["train_accuracy"], label="training accuracy")
    axis.plot(epochs, curve["validation_accuracy"], label="held-out grasps' accuracy")
    axis.set_ylim(0, 1)
    axis.set_xlabel("epoch (full batch)")
    axis.set_ylabel("teacher's action chosen")
    loss_axis = axis.twinx()
    loss_axis.plot(epochs, curve["train_loss"], color="0.5", linestyle=":", label="loss")
    loss_axis.set_ylabel("cross-entropy")
    axis.legend(loc="center right", fontsize=8)
    axis.set_title(f"Behaviour cloning from hindsight: {examples} decisions", fontsize=9)
    figure.savefig(path, dpi=110)
