"""Loading a saved Stable-Baselines3 model without running anything from the file.

An SB3 ``.zip`` holds the network weights as torch state dicts (SB3 reads them with
``torch.load(..., weights_only=True)``, which executes nothing) and a JSON ``data`` entry in
which the spaces, the policy class, the schedules and a few buffers are cloudpickled
(``":serialized:"``): unpickling those runs whatever code the file's author put there.

:func:`load_model` never unpickles them. Every pickled entry is replaced (SB3's
``custom_objects``) by an object built here from what tacgraph knows: the env's own spaces
(checked against the readable description the file stores beside each pickle), the
algorithm's own policy class, constant schedules read from their readable form, and empty
buffers that the next ``learn`` refills. A file with a pickled entry this module does not
know is refused before SB3 opens it. So a model file is as trusted as a data file: it can
hold wrong weights, but it cannot run code.
"""

from __future__ import annotations

import inspect
import json
import os
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

from gymnasium import spaces

__all__ = [
    "UnsafeModelError",
    "load_model",
    "load_replay_buffer",
    "safe_custom_objects",
    "save_replay_buffer",
]

#: Pickled entries that hold state the next ``learn`` rebuilds (or the env resets): None.
_REBUILT = (
    "_last_obs",
    "_last_episode_starts",
    "_last_original_obs",
    "ep_info_buffer",
    "ep_success_buffer",
    "rollout_buffer_class",
    "replay_buffer_class",
    "exploration_schedule",
    "action_noise",
)
#: Optimisers a saved ``policy_kwargs`` may name (A2C saves RMSprop).
_OPTIMIZERS = ("Adam", "AdamW", "RMSprop", "SGD")
#: The first stable-baselines3 that reads every .pth with torch.load(weights_only=True) and has
#: the schedule classes whose text this module parses.
_LEAST_SB3 = (2, 8)


def _version(text: str) -> tuple[int, ...]:
    return tuple(int(part) for part in re.findall(r"\d+", text)[:2])


_BOX = re.compile(r"'(\w+)': (Box\([^()]*\([^()]*\)[^()]*\))")


class UnsafeModelError(ValueError):
    """A model file that cannot be loaded without running code from it, or is not SB3's."""


def load_model(
    algo: str,
    path: str | os.PathLike,
    observation_space: spaces.Space,
    action_spaces: tuple[spaces.Space, ...],
    **kwargs: Any,
):
    """``ALGO.load(path, **kwargs)`` with every pickled entry replaced (module docstring).

    Args:
        algo: The SB3 algorithm's name (``ppo``, ``sac``, ...).
        path: The ``.zip``.
        observation_space: The env's observation space; the file's must be it, or (for a
            ``Dict``) a subset of its keys with the same boxes.
        action_spaces: The action spaces a model of this project may have; the file's must
            be one of them.
        **kwargs: Passed to SB3's ``load`` (``env``, ``device``, rollout sizes, ...).

    Raises:
        FileNotFoundError: If there is no such file.
        UnsafeModelError: For a file that is not an SB3 zip, is truncated, or carries a
            pickled entry this module cannot replace.
        ValueError: For spaces that do not match the env's.
    """
    from policies.train import import_sb3

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no trained model at {path} (make one with tacgraph train)")
    sb3 = import_sb3()
    if _version(sb3.__version__) < _LEAST_SB3:
        raise RuntimeError(
            f"stable-baselines3 {sb3.__version__} reads model weights with pickle; tacgraph needs "
            f">= {'.'.join(map(str, _LEAST_SB3))} (pip install -U stable-baselines3)"
        )
    algorithm = getattr(sb3, algo.upper())
    custom = safe_custom_objects(algorithm, path, observation_space, action_spaces)
    try:
        return algorithm.load(path, custom_objects=custom, **kwargs)
    except (KeyError, RuntimeError, zipfile.BadZipFile, EOFError, pickle.UnpicklingError) as error:
        raise UnsafeModelError(
            f"{path} is not a complete {algo.upper()} model ({type(error).__name__}: {error}); "
            "save it again with tacgraph train"
        ) from error


def safe_custom_objects(
    algorithm: Any,
    path: Path,
    observation_space: spaces.Space,
    action_spaces: tuple[spaces.Space, ...],
) -> dict[str, Any]:
    """The ``custom_objects`` that replace every pickled entry of ``path``'s ``data``.

    Raises:
        UnsafeModelError, ValueError: As :func:`load_model`.
    """
    data = _read_data(path)
    saved = data.get("policy_class", {})
    ours = algorithm.policy_aliases["MultiInputPolicy"]
    if isinstance(saved, dict) and saved.get("__module__") not in (None, ours.__module__):
        raise ValueError(
            f"{path} was saved by another algorithm than {algorithm.__name__} (its policy "
            f"comes from {saved['__module__']}); name the algorithm that trained it, e.g. "
            f"ppo:{path}"
        )
    # A plain "env" string would be handed to gym.make, which imports the module it names.
    custom: dict[str, Any] = {"env": None}
    for key, entry in data.items():
        if not (isinstance(entry, dict) and ":serialized:" in entry):
            continue
        if key in _REBUILT:
            custom[key] = None
        elif key == "observation_space":
            custom[key] = _observation_space(entry, observation_space, path)
        elif key == "action_space":
            custom[key] = _action_space(entry, action_spaces, path)
        elif key == "policy_class":
            alias = (
                "MultiInputPolicy"
                if isinstance(custom.get("observation_space", observation_space), spaces.Dict)
                else "MlpPolicy"
            )
            custom[key] = algorithm.policy_aliases[alias]
        elif key in ("lr_schedule", "clip_range", "clip_range_vf"):
            custom[key] = _constant_schedule(entry, key, path)
        elif key == "train_freq":
            default = inspect.signature(algorithm.__init__).parameters["train_freq"].default
            custom[key] = default
        elif key == "policy_kwargs":
            custom[key] = _policy_kwargs(entry, path)
        else:
            raise UnsafeModelError(
                f"{path} carries a pickled {key!r} entry, which loading would execute; "
                "tacgraph loads only the entries SB3 itself writes (retrain with tacgraph train)"
            )
    return custom


def _read_data(path: Path) -> dict[str, Any]:
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
            if "data" not in names or "policy.pth" not in names:
                raise UnsafeModelError(
                    f"{path} is not a Stable-Baselines3 model (no data or policy.pth inside)"
                )
            data = json.loads(archive.read("data"))
    except zipfile.BadZipFile as error:
        raise UnsafeModelError(f"{path} is not a zip file, or is truncated: {error}") from error
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise UnsafeModelError(f"{path}: its data entry is not JSON: {error}") from error
    if not isinstance(data, dict):
        raise UnsafeModelError(f"{path}: its data entry is not a JSON object")
    return data


def _observation_space(entry: dict, ours: spaces.Space, path: Path) -> spaces.Space:
    """The env's space, or the sub-``Dict`` of the file's keys, each box as ours."""
    if not isinstance(ours, spaces.Dict) or "Dict" not in str(entry.get(":type:")):
        raise ValueError(f"{path} was not trained on this env's Dict observations")
    theirs = dict(_BOX.findall(str(entry.get("spaces", ""))))
    if not theirs or any(
        key not in ours.spaces or repr(ours[key]) != box for key, box in theirs.items()
    ):
        raise ValueError(
            f"{path} was trained on a different observation space; retrain it with this "
            "version's tacgraph train"
        )
    return spaces.Dict({key: ours[key] for key in theirs})


def _action_space(entry: dict, candidates: tuple[spaces.Space, ...], path: Path) -> spaces.Space:
    kind = str(entry.get(":type:"))
    for space in candidates:
        if isinstance(space, spaces.Discrete) and "Discrete" in kind:
            if int(entry.get("n", -1)) == int(space.n):
                return space
        elif isinstance(space, spaces.Box) and "Box" in kind:
            if str(entry.get("_shape")) == str(list(space.shape)):
                return space
    raise ValueError(
        f"{path} acts in {kind} {entry.get('n', entry.get('_shape'))}, not in any of this "
        f"project's action spaces ({', '.join(map(str, candidates))})"
    )


def _constant_schedule(entry: dict, key: str, path: Path):
    from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule

    match = re.fullmatch(r"ConstantSchedule\(val=([-+0-9.eE]+)\)", str(entry.get("value_schedule")))
    if match is None:
        raise UnsafeModelError(
            f"{path}: its {key} is not a constant schedule that can be read without unpickling"
        )
    return FloatSchedule(ConstantSchedule(float(match.group(1))))


def _policy_kwargs(entry: dict, path: Path) -> dict[str, Any]:
    import torch

    kwargs = {key: value for key, value in entry.items() if not key.startswith(":")}
    optimizer = kwargs.pop("optimizer_class", None)
    if optimizer is not None:
        name = re.fullmatch(r"<class 'torch\.optim\.\w+\.(\w+)'>", str(optimizer))
        if name is None or name.group(1) not in _OPTIMIZERS:
            raise UnsafeModelError(f"{path}: policy_kwargs names an unknown optimiser {optimizer}")
        kwargs["optimizer_class"] = getattr(torch.optim, name.group(1))
    if any(isinstance(value, str) and value.startswith("<") for value in kwargs.values()):
        raise UnsafeModelError(f"{path}: policy_kwargs holds objects that only unpickling gives")
    return kwargs


#: The replay buffer's arrays that a checkpoint keeps (observations may be dicts of arrays).
_BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def save_replay_buffer(buffer, path: str | os.PathLike) -> Path:
    """Writes an SB3 replay buffer's arrays and position to ``path`` (``.npz``), atomically.

    SB3's own ``save_replay_buffer`` pickles the buffer object; this keeps plain arrays,
    which :func:`load_replay_buffer` reads with ``allow_pickle=False``.
    """
    import numpy as np

    arrays: dict[str, Any] = {"pos": np.asarray(buffer.pos), "full": np.asarray(buffer.full)}
    for name in _BUFFER_ARRAYS:
        value = getattr(buffer, name, None)
        if isinstance(value, dict):
            arrays.update({f"{name}/{key}": array for key, array in value.items()})
        elif value is not None:
            arrays[name] = value
    path = Path(path)
    partial = path.with_name(path.name + ".partial.npz")
    np.savez(partial, **arrays)
    os.replace(partial, path)
    return path


def load_replay_buffer(buffer, path: str | os.PathLike) -> None:
    """Fills ``buffer`` (the model's own, already built) from :func:`save_replay_buffer`'s file.

    Raises:
        ValueError: If the file's arrays are not the buffer's (another run's, or truncated).
    """
    import numpy as np

    with np.load(path, allow_pickle=False) as data:
        for name in _BUFFER_ARRAYS:
            target = getattr(buffer, name, None)
            items = target.items() if isinstance(target, dict) else [(None, target)]
            for key, array in items:
                if array is None:
                    continue
                stored = f"{name}/{key}" if key is not None else name
                if stored not in data.files or data[stored].shape != array.shape:
                    raise ValueError(
                        f"{path} does not hold this model's replay buffer ({stored}); "
                        "resume from a checkpoint of the same run"
                    )
                array[...] = data[stored]
        buffer.pos, buffer.full = int(data["pos"]), bool(data["full"])
