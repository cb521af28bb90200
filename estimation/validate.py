"""Argument checks shared by every public entry point of the three packages.

Each check returns the value in the type the caller works with, or raises ``ValueError`` with
a message that names the argument, says what was expected and shows what was given.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

_RIGID_TOL = 1e-6


def check_finite(name: str, value: Any, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """Returns ``value`` as a float array, or raises ValueError naming what is wrong.

    Args:
        name: How the caller calls the argument, for the message.
        value: Anything numpy can turn into a float array.
        shape: The expected shape; ``-1`` matches any length along that axis.

    Raises:
        ValueError: If ``value`` is not numeric, has another shape, or holds NaN or inf.
    """
    if type(value) is np.ndarray and value.dtype == np.float64:
        array = value  # the common case, on the estimator's hot path: no conversion
    else:
        try:
            array = np.asarray(value, dtype=float)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{name} must be numeric, got {type(value).__name__}") from error
    if shape is not None:
        matches = array.ndim == len(shape)
        if matches:
            for want, got in zip(shape, array.shape, strict=True):
                if want != -1 and want != got:
                    matches = False
        if not matches:
            expected = "x".join("N" if s == -1 else str(s) for s in shape)
            raise ValueError(f"{name} must have shape ({expected}), got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contains NaN or inf: {array!r}")
    return array


def check_int(name: str, value: Any, minimum: int | None = None) -> int:
    """Returns ``value`` as an int if it is an integer (not a bool) of at least ``minimum``.

    Raises:
        ValueError: Naming ``name``, for a non-integer or a value below ``minimum``.
    """
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be at least {minimum}, got {value}")
    return int(value)


def check_positive_int(name: str, value: Any) -> int:
    """Returns ``value`` as an int if it is a positive integer (not a bool).

    Raises:
        ValueError: Naming ``name``, for anything else.
    """
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def check_number(
    name: str, value: Any, minimum: float | None = None, maximum: float | None = None
) -> float:
    """Returns ``value`` as a float if it is a finite real number within the closed bounds.

    Raises:
        ValueError: Naming ``name``, for a non-number (a bool included), NaN, inf, or a value
            outside ``[minimum, maximum]``.
    """
    if isinstance(value, bool) or not isinstance(value, int | float | np.number):
        raise ValueError(f"{name} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be at least {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{name} must be at most {maximum}, got {value}")
    return float(value)


def check_positive(name: str, value: Any) -> float:
    """Returns ``value`` as a float if it is a finite real number above 0.

    Raises:
        ValueError: Naming ``name``, for a non-number, NaN, inf, or a value <= 0.
    """
    number = check_number(name, value)
    if number <= 0.0:
        raise ValueError(f"{name} must be positive, got {value}")
    return number


def check_choice(name: str, value: Any, choices: Iterable[str]) -> str:
    """Returns ``value`` if it is one of ``choices``.

    Raises:
        ValueError: Naming ``name`` and listing the choices.
    """
    options = tuple(choices)
    if value not in options:
        raise ValueError(f"unknown {name} {value!r}; choose one of {', '.join(options)}")
    return value


def check_rigid_transform(name: str, a_T_b: Any) -> np.ndarray:
    """Returns ``a_T_b`` as a (4, 4) float array if it is a proper rigid transform.

    Raises:
        ValueError: If it is not 4x4, not finite, its rotation is not orthonormal with
            determinant +1, or its last row is not [0, 0, 0, 1].
    """
    pose = check_finite(name, a_T_b, (4, 4))
    rotation = pose[:3, :3]
    if not np.allclose(rotation.T @ rotation, np.eye(3), atol=_RIGID_TOL):
        raise ValueError(
            f"{name} is not a rigid transform: its rotation block is not orthonormal "
            f"(|R^T R - I| = {np.abs(rotation.T @ rotation - np.eye(3)).max():.2e})"
        )
    if np.linalg.det(rotation) < 0:
        raise ValueError(f"{name} is not a rigid transform: its rotation is a reflection (det < 0)")
    if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0], atol=_RIGID_TOL):
        raise ValueError(f"{name} is not a rigid transform: last row is {pose[3]}, not [0 0 0 1]")
    return pose


def check_generator(name: str, rng: Any) -> np.random.Generator:
    """Returns ``rng`` if it is a ``numpy.random.Generator``.

    Raises:
        TypeError: Naming ``name`` and what was given, with the fix.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(
            f"{name} must be a numpy.random.Generator, got {type(rng).__name__}: pass "
            "np.random.default_rng(seed)"
        )
    return rng


def check_seed(name: str, seed: Any) -> int | None:
    """Returns ``seed`` as an int (or None): a non-negative integer, not a bool or float.

    Raises:
        ValueError: Naming ``name`` and the value, with what a seed must be.
    """
    if seed is None:
        return None
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(
            f"{name} must be a non-negative integer or None, got {seed!r} "
            f"({type(seed).__name__}); pass e.g. seed=0"
        )
    return int(seed)


def check_output_dir(name: str, folder: Any) -> Path:
    """Makes ``folder`` (and its parents) and checks that files can be written into it.

    Called before a long job, so that a bad location fails at once rather than when the
    job's results are ready.

    Raises:
        ValueError: Naming ``name`` and the path: an existing file, or a folder that cannot
            be made or written to.
    """
    path = Path(folder)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{name} {path} is a file; give a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".tacgraph-probe-"):
            pass
    except OSError as error:
        raise ValueError(f"cannot write into {name} {path}: {error}") from error
    return path


def check_output_file(name: str, file: Any) -> Path:
    """Checks that ``file`` can be written: not a folder, its folder made and writable.

    Raises:
        ValueError: Naming ``name`` and the path.
    """
    path = Path(file)
    if path.is_dir():
        raise ValueError(f"{name} {path} is a folder; give a file name")
    try:
        check_output_dir(name, path.parent)
    except ValueError as error:
        raise ValueError(f"cannot write {name} {path}: {error}") from error
    return path
