"""Imitation of the hindsight search: where the learned active-touch policy starts.

**Demonstrations.** For each grasp of the training objects the hindsight search
(:func:`policies.evaluation.hindsight.greedy_search`) runs in the discrete env
(``TacGraph/PegInsertionDiscrete-v0``), trying the seven canonical pokes and keeping, at each
budget, the sequence whose insertion turns out best (a success, then the lower final ADD).
The search extends one greedy chain of pokes, and at every state along it plays every
remaining poke once and inserts: so each state, the env's observation after k pokes, comes
with the outcome of each of the eight actions from there (a poke then the insertion, or the
insertion now; NaN for the pokes already made). Each budget b gives one example per state
k < b, with ``pokes_left`` = b − k, labelled with those outcomes and with the teacher's
action: the next poke of the budget's best sequence, or insert where it stops. The search
uses the simulator's truth; the policy learns to act without it. Grasp i is drawn from
``objects[i mod O]`` at ``clearances[(i div O) mod C]``.

**Training.** SB3's ``MultiInputPolicy`` (an actor-critic, so that PPO can fine-tune it:
``tacgraph train --algo ppo --discrete --init PATH``), full-batch Adam, a fifth of the grasps
held out for validation. With ``target="outcomes"`` (the default) each action's logit is
fitted, by binary cross-entropy, to whether that action inserted: the logits become the
log-odds of success, so the deterministic action (the largest logit) is the one most likely
to insert given what the policy sees. Inserting after k ≥ 1 pokes is labelled 0: along the
chain its outcome is by construction the best of the state before (the chain took that
poke), a label biased upwards, and the demonstrations hold no unbiased one; so a fitted
policy spends its budget (:func:`fit_targets`). With
``target="teacher"`` the logits are fitted by cross-entropy to the teacher's action. The
model is saved as a PPO zip, so ``--policies ppo:PATH`` evaluates it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import os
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
    "demonstrate_on_policy",
    "fit_targets",
    "fold_input_scaling",
    "reference_success",
    "train_imitation",
]

#: The discrete env's insert action.
COMMIT_ACTION = len(CANONICAL_POKES)
#: The default training objects: the paper's three training objects and the procedural
#: training set (each reset draws one peg), in turn. The paper's test objects and the
#: procedural test set are never among them.
TRAINING_OBJECTS = ("cylinder", "rectangle", "quarter_cylinder", "procedural-train")
#: The :class:`ImitationConfig` fields that decide the demonstrations.
DATA_FIELDS = ("objects", "clearances", "grasps", "seed", "budgets", "particles")
#: What the logits are fitted to (:class:`ImitationConfig`).
TARGETS = ("outcomes", "teacher")


@dataclass(frozen=True)
class ImitationConfig:
    """One behaviour-cloning run.

    Attributes:
        objects: The env objects the grasps cycle through (names, or a set such as
            ``procedural-train``).
        clearances: The fixture clearances (mm) the grasps cycle through, each object's
            grasps in turn (module docstring).
        grasps: Demonstration grasps in all.
        seed: Grasp i is the env's ``reset(seed=seed + i)``; also seeds the network.
        budgets: The budgets demonstrated (the env's ``max_pokes`` is the largest).
        particles: TacGraph's K inside the env.
        epochs: Full-batch Adam steps.
        learning_rate: Adam's step size.
        weight_decay: AdamW's decoupled weight decay (0: plain Adam).
        hidden: Widths of the policy's hidden layers (none: a linear policy).
        target: ``outcomes`` (each action's logit fitted to whether it inserted) or
            ``teacher`` (the teacher's action by cross-entropy).
        init: With ``dagger_grasps``: the learned policy (a discrete zip) whose own states
            are labelled too.
        dagger_grasps: DAgger: the first this many grasps are played by ``init`` and the
            states it reaches labelled with every action's outcome (0: none).
        normalise: Fit on inputs scaled to zero mean and unit variance over the training
            examples, then fold the scaling into the first layers, so that the saved model
            takes the env's observations as they are.

    Raises:
        ValueError: For a count that is not a positive integer, no objects, budgets or
            clearances, a clearance that is not positive, or an unknown target.
    """

    objects: tuple[str, ...] = TRAINING_OBJECTS
    clearances: tuple[float, ...] = (3.0, 2.0)
    grasps: int = 60
    seed: int = 100_000
    budgets: tuple[int, ...] = (1, 2, 3)
    particles: int = 4
    epochs: int = 300
    learning_rate: float = 1e-2
    weight_decay: float = 0.0
    hidden: tuple[int, ...] = ()
    target: str = "outcomes"
    init: str | None = None
    dagger_grasps: int = 0
    normalise: bool = True

    def __post_init__(self):
        for name in ("objects", "clearances", "budgets", "hidden"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
            if name != "hidden" and not getattr(self, name):
                raise ValueError(f"{name}: give at least one")
        for name in ("grasps", "epochs", "particles"):
            check_positive_int(name, getattr(self, name))
        for value in (*self.budgets, *self.hidden):
            check_positive_int("budgets and hidden widths", value)
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be positive, got {self.learning_rate}")
        if not self.weight_decay >= 0:
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay}")
        if not all(float(c) > 0 for c in self.clearances):
            raise ValueError(f"clearances must be positive (mm), got {self.clearances}")
        if self.dagger_grasps < 0 or int(self.dagger_grasps) != self.dagger_grasps:
            raise ValueError(f"dagger_grasps must be a whole number >= 0, got {self.dagger_grasps}")
        if self.dagger_grasps and (self.init is None or self.max_budget < 2):
            raise ValueError(
                "DAgger (dagger_grasps > 0) needs init, a learned policy's zip (--init PATH), "
                "and a largest budget of at least 2"
            )
        if self.target not in TARGETS:
            raise ValueError(f"target must be one of {', '.join(TARGETS)}, got {self.target!r}")

    @property
    def max_budget(self) -> int:
        """The env's ``max_pokes``."""
        return max(self.budgets)

    def grasp(self, index: int) -> tuple[str, float]:
        """Grasp ``index``'s object and clearance (mm)."""
        count = len(self.objects)
        return self.objects[index % count], self.clearances[index // count % len(self.clearances)]


@dataclass(frozen=True)
class Demonstrations:
    """Labelled decisions.

    Attributes:
        observations: key -> (N, ...) float32, the env's observations.
        actions: (N,) the teacher's discrete actions.
        grasps: (N,) the grasp index each example comes from.
        budgets: (N,) the budget of the demonstration it belongs to.
        inserted: (G,) whether each grasp's best sequence at the largest budget inserted.
        outcomes: (N, 8) float32, whether each action from this state inserted (1 or 0; NaN
            for a poke already made, and everywhere in files saved before outcomes were kept).
        on_policy: (N,) bool, states a learned policy reached with its own pokes (DAgger:
            :func:`demonstrate_on_policy`; their ``actions`` are -1, no teacher's); None:
            none are.
    """

    observations: dict[str, np.ndarray]
    actions: np.ndarray
    grasps: np.ndarray
    budgets: np.ndarray
    inserted: np.ndarray
    outcomes: np.ndarray
    on_policy: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.on_policy is None:
            object.__setattr__(self, "on_policy", np.zeros(len(self.actions), bool))

    def save(self, path: str | Path) -> None:
        """Writes an ``.npz`` (plain arrays: loading it runs no code), atomically."""
        arrays: dict[str, Any] = {f"obs.{key}": value for key, value in self.observations.items()}
        arrays |= {"actions": self.actions, "grasps": self.grasps, "budgets": self.budgets,
                   "inserted": self.inserted, "outcomes": self.outcomes,
                   "on_policy": self.on_policy}  # fmt: skip
        path = Path(path)
        partial = path.with_name(path.name + ".partial")
        with partial.open("wb") as file:
            np.savez_compressed(file, **arrays)
        os.replace(partial, path)

    @classmethod
    def concatenate(cls, parts: Sequence[Demonstrations]) -> Demonstrations:
        """The parts' decisions one after another (``inserted`` likewise, grasp by grasp)."""
        keys = list(parts[0].observations)
        return cls(
            {key: np.concatenate([part.observations[key] for part in parts]) for key in keys},
            *(np.concatenate([getattr(part, name) for part in parts])
              for name in ("actions", "grasps", "budgets", "inserted", "outcomes",
                           "on_policy")),
        )  # fmt: skip

    @classmethod
    def load(cls, path: str | Path) -> Demonstrations:
        """Reads what :meth:`save` wrote (``allow_pickle=False``)."""
        with np.load(path, allow_pickle=False) as data:
            observations = {k[4:]: data[k] for k in data.files if k.startswith("obs.")}
            actions = data["actions"]
            outcomes = (
                data["outcomes"]
                if "outcomes" in data.files
                else np.full((len(actions), COMMIT_ACTION + 1), np.nan, np.float32)
            )
            on_policy = data["on_policy"] if "on_policy" in data.files else None
            return cls(observations, actions, data["grasps"], data["budgets"],
                       data["inserted"], outcomes, on_policy)  # fmt: skip


class _Decision(NamedTuple):
    """One labelled decision.

    The observation, the teacher's action, its grasp and budget, and the (8,) outcome of
    each action from it (NaN where not played).
    """

    observation: dict[str, np.ndarray]
    action: int
    grasp: int
    budget: int
    outcomes: np.ndarray


def _make_env(object_spec: str, config: ImitationConfig, clearance_mm: float = 3.0):
    """The discrete env as training makes it (:func:`policies.train.env_kwargs`)."""
    import gymnasium as gym

    from policies.train import TrainConfig, env_kwargs

    kwargs = env_kwargs(TrainConfig(object=object_spec, particles=config.particles))
    return gym.make(
        "TacGraph/PegInsertionDiscrete-v0",
        max_pokes=config.max_budget,
        clearance_mm=clearance_mm,
        **kwargs,
    )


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
        The labelled decisions at every state of the greedy chain below each budget, and
        whether the best sequence at the largest budget inserted.
    """
    object_spec, clearance_mm = config.grasp(grasp)
    env = _make_env(object_spec, config, clearance_mm)
    seed = config.seed + grasp
    played: dict[tuple[int, ...], tuple[bool, float]] = {}
    try:

        def outcome(actions: tuple[int, ...]) -> tuple[bool, float]:
            _, info = _play(env, seed, actions)
            played[actions] = (bool(info["is_success"]), -float(info["add_mm"]))
            return played[actions]

        found = greedy_search(
            outcome, config.budgets, range(COMMIT_ACTION), key=lambda result: result
        )
        chain = _greedy_chain(played, config.max_budget)
        seen, _ = _play(env, seed, chain)  # the observation at every state of the chain
    finally:
        env.close()
    rows = []
    for budget, (sequence, _) in found.items():
        assert sequence == chain[: len(sequence)]
        for k in range(min(budget, len(chain) + 1)):
            action = sequence[k] if k < len(sequence) else COMMIT_ACTION
            prefix = chain[:k]
            outcomes = np.full(COMMIT_ACTION + 1, np.nan, np.float32)
            for candidate in range(COMMIT_ACTION):
                extension = (*prefix, candidate)
                if extension in played:
                    outcomes[candidate] = played[extension][0]
            outcomes[COMMIT_ACTION] = played[prefix][0]
            rows.append(_Decision(seen[k], action, grasp, budget, outcomes))
    return rows, bool(found[config.max_budget][1][0])


def _greedy_chain(
    played: dict[tuple[int, ...], tuple[bool, float]], max_budget: int
) -> tuple[int, ...]:
    """The chain of pokes :func:`greedy_search` extended.

    At each step the best one-poke extension played (the first on a tie), up to
    ``max_budget`` pokes or the last one played.
    """
    chain: tuple[int, ...] = ()
    while len(chain) < max_budget:
        extensions = [(*chain, c) for c in range(COMMIT_ACTION) if (*chain, c) in played]
        if not extensions:
            break
        best = extensions[0]
        for extension in extensions[1:]:
            if played[extension] > played[best]:
                best = extension
        chain = best
    return chain


def demonstrate_on_policy(
    config: ImitationConfig, model: str | Path, grasp: int
) -> tuple[list[_Decision], bool]:
    """DAgger's labels: the states a learned policy reaches on grasp ``grasp``.

    The policy (a discrete zip, e.g. :func:`train_imitation`'s) makes its own pokes, each at
    most once and never inserting early, up to ``max_budget - 1`` of them, seeing the
    largest budget's ``pokes_left``; after each, every remaining poke is played and the
    insertion, and so is inserting at once. Those outcomes are of the learner's states, so
    none is biased by a teacher's choice. Each budget b above the state's k gives a row with
    ``pokes_left`` = b − k and action -1 (no teacher's).

    Returns:
        The rows, and whether the policy's own pokes to the largest budget inserted.
    """
    from policies.learned import LearnedPolicy

    actor = LearnedPolicy("ppo", model).actor
    if actor is None:
        raise ValueError(f"{model}: DAgger needs a discrete model of linear and tanh layers")
    object_spec, clearance_mm = config.grasp(grasp)
    env = _make_env(object_spec, config, clearance_mm)
    seed = config.seed + grasp
    states: list[tuple[tuple[int, ...], dict[str, np.ndarray]]] = []
    try:
        observation, _ = env.reset(seed=seed)
        made: tuple[int, ...] = ()
        for _ in range(config.max_budget - 1):
            made = (*made, _learner_poke(actor, observation, made))
            observation, _, terminated, _, _ = env.step(made[-1])
            if terminated:
                break
            states.append((made, observation))
        rows = []
        inserted = False
        for prefix, seen in states:
            outcomes = np.full(COMMIT_ACTION + 1, np.nan, np.float32)
            for candidate in (c for c in range(COMMIT_ACTION) if c not in prefix):
                _, info = _play(env, seed, (*prefix, candidate))
                outcomes[candidate] = bool(info["is_success"])
            _, info = _play(env, seed, prefix)
            outcomes[COMMIT_ACTION] = bool(info["is_success"])
            for budget in config.budgets:
                if budget > len(prefix):
                    rows.append(_Decision(seen, -1, grasp, budget, outcomes))
            if len(prefix) == config.max_budget - 1:
                inserted = bool(outcomes[_learner_poke(actor, seen, prefix)] == 1.0)
    finally:
        env.close()
    return rows, inserted


def _learner_poke(actor: Any, observation: dict[str, np.ndarray], made: tuple[int, ...]) -> int:
    """The learner's next poke in DAgger: its largest logit among the pokes not made yet."""
    logits = actor.logits(observation)
    logits[[*made, COMMIT_ACTION]] = -np.inf
    return int(np.argmax(logits))


def collect_demonstrations(
    config: ImitationConfig,
    progress: bool = True,
    backend: Backend | None = None,
    cache: str | Path | None = None,
    model: str | Path | None = None,
) -> Demonstrations:
    """Runs the hindsight search on ``config.grasps`` grasps and labels their decisions.

    With ``model``, the states that model reaches are labelled instead (DAgger:
    :func:`demonstrate_on_policy`).

    Args:
        config: The demonstrations to collect.
        progress: Show a tqdm bar over grasps.
        backend: Where the grasps run, one task each (:class:`Backend`, e.g. Ray); None: one
            after another here. The demonstrations do not depend on it.
        cache: A folder that keeps each finished grasp (``grasp_<i>.npz``) as it finishes;
            grasps already there are read, not searched again, so a killed run resumes and
            a run with more grasps reuses those of a smaller one. The caller checks that
            the folder's grasps are of this config (:func:`train_imitation` does).
        model: A learned policy's zip, for DAgger's states; None: the hindsight search's.
    """
    folder = None if cache is None else Path(cache)
    parts: dict[int, Demonstrations] = {}
    todo = []
    for grasp in range(config.grasps):
        path = None if folder is None else folder / f"grasp_{grasp:06d}.npz"
        if path is not None and path.is_file():
            parts[grasp] = Demonstrations.load(path)
        else:
            todo.append(grasp)
    if model is None:
        search = functools.partial(demonstrate, config)
    else:
        search = functools.partial(demonstrate_on_policy, config, str(model))
    desc = "demonstrations" if model is None else "DAgger states"
    with tqdm(total=config.grasps, initial=len(parts), desc=desc,
              disable=not progress) as bar:  # fmt: skip
        results: Generator[tuple[int, tuple[list[_Decision], bool]], None, None]
        if backend is None:
            results = ((index, search(grasp)) for index, grasp in enumerate(todo))
        else:
            results = backend.map(search, todo)  # yields (index into todo, result)
        with contextlib.closing(results):  # an error here cancels the grasps under way
            for index, (rows, inserted) in results:
                grasp = todo[index]
                parts[grasp] = _labelled(rows, inserted, on_policy=model is not None)
                if folder is not None:
                    parts[grasp].save(folder / f"grasp_{grasp:06d}.npz")
                bar.update()
    return Demonstrations.concatenate([parts[grasp] for grasp in range(config.grasps)])


def _labelled(rows: list[_Decision], inserted: bool, on_policy: bool = False) -> Demonstrations:
    """One grasp's decisions as :class:`Demonstrations` (a learner's states: ``on_policy``)."""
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
        np.array([inserted]),
        np.stack([row.outcomes for row in rows]).astype(np.float32),
        np.full(len(rows), on_policy),
    )


def behaviour_cloning(
    demonstrations: Demonstrations, config: ImitationConfig, env: Any
) -> tuple[PPO, dict[str, list[float]]]:
    """Fits a PPO ``MultiInputPolicy`` to the demonstrations (``config.target``).

    Args:
        demonstrations: The labelled decisions.
        config: The target, epochs, step size, widths and seed.
        env: An env with the demonstrations' spaces (the discrete env).

    Returns:
        The model, and its curve per epoch: ``train_loss``; ``train_accuracy`` and
        ``validation_accuracy``, how often the largest logit is the teacher's action; and
        ``train_success`` and ``validation_success``, how often the largest logit among the
        actions played from a state is one that inserted (validation: the grasps whose
        index is 4 mod 5).

    Raises:
        ValueError: For ``target="outcomes"`` on demonstrations without outcomes.
    """
    import torch
    from stable_baselines3 import PPO

    played = np.isfinite(demonstrations.outcomes)
    if config.target == "outcomes" and not played.any():
        raise ValueError(
            "these demonstrations keep no outcomes (saved by an older version): collect them "
            "again, or train with target='teacher'"
        )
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
    train_rows = np.flatnonzero(~held_out)
    scaling = {}
    if config.normalise:
        for key, value in tensors.items():
            rows = value[torch.as_tensor(train_rows)].reshape(len(train_rows), -1)
            mean, std = rows.mean(dim=0), rows.std(dim=0, unbiased=False)
            scale = torch.where(std > 1e-8, std, torch.ones_like(std))
            scaling[key] = (mean, scale)
            tensors[key] = ((value.reshape(len(value), -1) - mean) / scale).reshape(value.shape)
    actions = torch.as_tensor(demonstrations.actions, dtype=torch.long)
    mask = torch.as_tensor(played)
    targets = torch.as_tensor(fit_targets(demonstrations))
    train_index = torch.as_tensor(np.flatnonzero(~held_out))
    valid_index = torch.as_tensor(np.flatnonzero(held_out))
    optimizer = torch.optim.AdamW(
        policy.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    curve: dict[str, list[float]] = {
        key: [] for key in ("train_loss", "train_accuracy", "validation_accuracy",
                            "train_success", "validation_success")
    }  # fmt: skip
    policy.set_training_mode(True)

    def logits_of(index: torch.Tensor) -> torch.Tensor:
        # The action net's raw output: the Categorical's ``logits`` are normalised (a
        # log-softmax), which would leave the level of each logit unfitted.
        batch = {key: value[index] for key, value in tensors.items()}
        features = policy.extract_features(batch, policy.pi_features_extractor)
        assert isinstance(features, torch.Tensor)  # PPO's extractor is shared: one tensor
        return policy.action_net(policy.mlp_extractor.forward_actor(features))

    def scores(index: torch.Tensor) -> tuple[float, float]:
        if len(index) == 0:
            return float("nan"), float("nan")
        with torch.no_grad():
            logits = logits_of(index)
            taught = actions[index] >= 0  # the teacher's states (a learner's have -1)
            matched = logits.argmax(dim=1)[taught] == actions[index][taught]
            accuracy = float(matched.float().mean()) if bool(taught.any()) else float("nan")
            playable = mask[index]
            rows = playable.any(dim=1)
            chosen = logits.masked_fill(~playable, -torch.inf).argmax(dim=1, keepdim=True)
            won = targets[index].gather(1, chosen)[:, 0]
            success = float(won[rows].mean()) if bool(rows.any()) else float("nan")
            return accuracy, success

    for _ in range(config.epochs):
        logits = logits_of(train_index)
        if config.target == "outcomes":
            losses = torch.nn.functional.binary_cross_entropy_with_logits(
                logits, targets[train_index], reduction="none"
            )
            loss = losses[mask[train_index]].mean()
        else:
            taught = actions[train_index] >= 0
            loss = torch.nn.functional.cross_entropy(logits[taught], actions[train_index][taught])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        curve["train_loss"].append(loss.item())
        for part, index in (("train", train_index), ("validation", valid_index)):
            accuracy, success = scores(index)
            curve[f"{part}_accuracy"].append(accuracy)
            curve[f"{part}_success"].append(success)
    policy.set_training_mode(False)
    if scaling:
        fold_input_scaling(policy, scaling)
    return model, curve


def fold_input_scaling(policy: Any, scaling: dict[str, tuple[Any, Any]]) -> None:
    """Folds an input scaling into an SB3 ``MultiInputPolicy``'s first layers, in place.

    A policy fitted on ``(x[key] - mean) / scale`` then gives the same outputs on ``x``:
    each first linear layer's weights are divided by the scale and its bias takes the mean.

    Args:
        policy: The policy (``CombinedExtractor`` of flattened Box inputs, linear layers).
        scaling: key -> (mean, scale), flat float tensors of each key's size.
    """
    import torch

    extractor = policy.features_extractor
    mean = torch.cat([scaling[key][0] for key in extractor.extractors])
    scale = torch.cat([scaling[key][1] for key in extractor.extractors])
    firsts = []
    for net, head in ((policy.mlp_extractor.policy_net, policy.action_net),
                      (policy.mlp_extractor.value_net, policy.value_net)):  # fmt: skip
        linears = [module for module in net if isinstance(module, torch.nn.Linear)]
        firsts.append(linears[0] if linears else head)
    with torch.no_grad():
        for layer in firsts:
            weight = layer.weight / scale
            layer.bias -= weight @ mean
            layer.weight.copy_(weight)


def fit_targets(demonstrations: Demonstrations) -> np.ndarray:
    """(N, 8) float32: what each action's logit is fitted to (NaN as 0; masked anyway).

    The outcomes, except inserting after k >= 1 pokes of the hindsight chain, labelled 0:
    there that outcome is by construction the best of the state before's pokes (the chain
    took it), a label biased upwards that taught a fitted policy to insert after one poke
    whatever the budget. With 0 the fitted policy spends its budget.
    """
    targets = np.nan_to_num(demonstrations.outcomes).astype(np.float32)
    chain = ~np.asarray(demonstrations.on_policy, bool)  # a learner's states are unbiased
    targets[chain & (demonstrations.observations["pokes_used"][:, 0] > 0), COMMIT_ACTION] = 0.0
    return targets


def reference_success(demonstrations: Demonstrations) -> dict[str, float]:
    """How often a random action and the best one in hindsight insert.

    Over the decisions with outcomes: ``random`` is the mean
    outcome of the actions from each state, ``hindsight`` whether any of them inserted.
    """
    played = np.isfinite(demonstrations.outcomes)
    rows = played.any(axis=1)
    if not rows.any():
        return {"random": float("nan"), "hindsight": float("nan")}
    outcomes = np.where(played, demonstrations.outcomes, np.nan)[rows]
    return {
        "random": float(np.nanmean(np.nanmean(outcomes, axis=1))),
        "hindsight": float(np.nanmax(outcomes, axis=1).mean()),
    }


def train_imitation(
    config: ImitationConfig,
    out: str | Path,
    progress: bool = True,
    backend: Backend | None = None,
) -> dict[str, Any]:
    """Collects demonstrations (or reuses ``out/demonstrations.npz``), clones, and saves.

    Each grasp's demonstrations are kept in ``out/grasps/`` as it finishes and read back by
    a rerun (after a kill, or with more ``grasps``), whose training fields (target, epochs,
    widths, ...) may differ; a rerun with other :data:`DATA_FIELDS` (grasps aside) is refused.
    DAgger (``dagger_grasps``) in a new ``out`` uses the ``grasps/`` beside its ``init`` model
    where their fields match, so a bc run's demonstrations serve its DAgger run too.

    The demonstrations' grasps run on ``backend`` (:func:`collect_demonstrations`).

    Writes ``demonstrations.npz``, ``model.zip`` (a PPO zip), ``config.json`` and
    ``learning_curve.png`` (accuracy and loss against epochs) into ``out``.

    Returns:
        A summary: examples, grasps, the teacher's insertions, final accuracies, paths.

    Raises:
        RuntimeError: Without stable-baselines3 (the ``train`` extra), before any work.
        ValueError: If ``out/grasps/`` holds demonstrations of other data fields.
    """
    from policies.train import import_sb3

    import_sb3()  # fails before the demonstrations, with the command that installs it
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    current = _jsonable(config)
    cache = out / "grasps"
    wanted = _data_fields(config)
    if config.init is not None and not cache.exists():
        # DAgger in a folder of its own: the init's run's demonstrations, where they match.
        theirs = Path(config.init).parent / "grasps"
        if (theirs / "config.json").is_file():
            if json.loads((theirs / "config.json").read_text()) == wanted:
                cache = theirs
    _claim_cache(cache, wanted, "demonstrations")
    demonstrations = collect_demonstrations(config, progress, backend, cache=cache)
    teacher_inserted = int(demonstrations.inserted.sum())  # the hindsight grasps' alone
    if config.dagger_grasps:
        assert config.init is not None  # ImitationConfig checks it
        demonstrations = Demonstrations.concatenate(
            [demonstrations, _dagger_states(config, out, progress, backend)]
        )
    demonstrations.save(out / "demonstrations.npz")
    (out / "config.json").write_text(json.dumps(current, indent=2) + "\n")
    env = _make_env(config.objects[0], config)
    try:
        model, curve = behaviour_cloning(demonstrations, config, env)
    finally:
        env.close()
    model.save(out / "model.zip")
    (out / "curve.json").write_text(json.dumps(curve) + "\n")
    references = reference_success(demonstrations)
    _plot_curve(curve, out / "learning_curve.png", len(demonstrations.actions), config.target,
                references)  # fmt: skip
    return {
        "examples": int(len(demonstrations.actions)),
        "dagger_states": int(np.asarray(demonstrations.on_policy, bool).sum()),
        "grasps": int(config.grasps),
        "teacher_inserted": teacher_inserted,
        "target": config.target,
        "train_accuracy": curve["train_accuracy"][-1],
        "validation_accuracy": curve["validation_accuracy"][-1],
        "train_success": curve["train_success"][-1],
        "validation_success": curve["validation_success"][-1],
        "random_success": references["random"],
        "hindsight_success": references["hindsight"],
        "model": str(out / "model.zip"),
    }


def _dagger_states(
    config: ImitationConfig, out: Path, progress: bool, backend: Backend | None
) -> Demonstrations:
    """The states ``config.init`` reaches on the first ``dagger_grasps`` grasps, labelled.

    Kept in ``out/dagger/`` grasp by grasp; the folder holds one model's states only.
    """
    assert config.init is not None
    model = Path(config.init)
    if not model.is_file():
        raise FileNotFoundError(f"--init {model}: no such model (train one with --algo bc)")
    cache = out / "dagger"
    wanted = {**_data_fields(config), "model": hashlib.sha256(model.read_bytes()).hexdigest()}
    _claim_cache(cache, wanted, "DAgger states")
    playing = dataclasses.replace(config, grasps=config.dagger_grasps)
    return collect_demonstrations(playing, progress, backend, cache=cache, model=model)


def _data_fields(config: ImitationConfig) -> dict[str, Any]:
    """The :data:`DATA_FIELDS` that a folder of kept grasps is of (any count of grasps)."""
    current = _jsonable(config)
    return {name: current[name] for name in DATA_FIELDS if name != "grasps"}


def _claim_cache(cache: Path, wanted: dict[str, Any], what: str) -> None:
    """Makes ``cache`` the folder of ``wanted``'s grasps, or ValueError if it holds others'."""
    cache_config = cache / "config.json"
    if cache_config.is_file():
        saved = json.loads(cache_config.read_text())
        if saved != wanted:
            changed = ", ".join(name for name in wanted if saved.get(name) != wanted[name])
            raise ValueError(
                f"{cache} holds {what} of another {changed}; give another --out, or remove "
                "that folder to collect them again"
            )
    cache.mkdir(exist_ok=True)
    cache_config.write_text(json.dumps(wanted, indent=2) + "\n")


def _jsonable(config: ImitationConfig) -> dict[str, Any]:
    return json.loads(json.dumps(asdict(config)))


def _plot_curve(
    curve: dict[str, list[float]],
    path: Path,
    examples: int,
    target: str,
    references: dict[str, float],
) -> None:
    """Accuracy (teacher) or the chosen action's success (outcomes), and the loss, by epoch."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(6, 3.4), constrained_layout=True)
    axis = figure.subplots()
    epochs = np.arange(1, len(curve["train_loss"]) + 1)
    if target == "outcomes":
        axis.plot(epochs, curve["train_success"], label="training states")
        axis.plot(epochs, curve["validation_success"], label="held-out grasps' states")
        for name, style in (("random", "--"), ("hindsight", "-.")):
            axis.axhline(references[name], color="0.3", linestyle=style, linewidth=0.8,
                         label=f"{name} action (all states)")  # fmt: skip
        axis.set_ylabel("the chosen action inserts")
        title = f"Imitation of the hindsight outcomes: {examples} states"
    else:
        axis.plot(epochs, curve["train_accuracy"], label="training accuracy")
        axis.plot(epochs, curve["validation_accuracy"], label="held-out grasps' accuracy")
        axis.set_ylabel("teacher's action chosen")
        title = f"Behaviour cloning from hindsight: {examples} decisions"
    axis.set_ylim(0, 1)
    axis.set_xlabel("epoch (full batch)")
    loss_axis = axis.twinx()
    loss_axis.plot(epochs, curve["train_loss"], color="0.5", linestyle=":", label="loss")
    loss_axis.set_ylabel("binary cross-entropy" if target == "outcomes" else "cross-entropy")
    axis.legend(loc="lower right", fontsize=8)
    axis.set_title(title, fontsize=9)
    figure.savefig(path, dpi=110)
