"""Checks every field of a frozen config dataclass against its annotation, once, when built.

A config's ``__post_init__`` calls :func:`check_fields` with the fields that must be
positive, non-negative, fractions or ordered ranges; the field types themselves come from the
annotations. So ``WorldConfig(time_step_s=0.0)``, ``friction=-1``, ``vision="no"`` or a NaN
sigma fail where they are written, with the class, the field, the value and what it must
be, instead of deep inside a simulation that then never ends.
"""

from __future__ import annotations

import dataclasses
import math
import os
import types
import typing
from collections.abc import Iterable
from typing import Any

import numpy as np

__all__ = ["check_fields"]


def check_fields(
    config: Any,
    *,
    positive: Iterable[str] = (),
    non_negative: Iterable[str] = (),
    fractions: Iterable[str] = (),
    ordered: Iterable[str] = (),
    unbounded: Iterable[str] = (),
) -> None:
    """Checks (and normalises, e.g. a list to a tuple) every field of the dataclass ``config``.

    Args:
        config: A frozen dataclass instance; called from its ``__post_init__``.
        positive: Numeric fields (or tuples of them) that must be > 0.
        non_negative: ... that must be >= 0.
        fractions: ... that must lie in [0, 1].
        ordered: Pair fields ``(low, high)`` that must have ``low <= high``.
        unbounded: Float fields that may be +inf (meaning "no limit"); NaN never passes.

    Raises:
        ValueError: Naming the class, the field, the value and the fix.
    """
    cls = type(config)
    hints = typing.get_type_hints(cls)
    unbounded = set(unbounded)
    for field in dataclasses.fields(cls):
        value = getattr(config, field.name)
        if field.name in unbounded and isinstance(value, float) and value == math.inf:
            continue
        checked = _check(f"{cls.__name__}.{field.name}", value, hints.get(field.name, Any))
        if checked is not value:
            object.__setattr__(config, field.name, checked)
    rules = (
        (positive, lambda x: x > 0, "must be > 0"),
        (non_negative, lambda x: x >= 0, "must be >= 0"),
        (fractions, lambda x: 0 <= x <= 1, "must lie in [0, 1]"),
    )
    for names, holds, words in rules:
        for name in names:
            value = getattr(config, name)
            values = value if isinstance(value, tuple) else (value,)
            if not all(holds(item) for item in values):
                raise ValueError(f"{cls.__name__}.{name} {words}, got {value!r}")
    for name in ordered:
        low, high = getattr(config, name)
        if low > high:
            raise ValueError(
                f"{cls.__name__}.{name} must be a (low, high) range with low <= high, "
                f"got {(low, high)!r}"
            )


def _check(name: str, value: Any, hint: Any) -> Any:
    origin = typing.get_origin(hint)
    if hint is Any or hint is object:
        return value
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(hint)
        if value is None and type(None) in options:
            return value
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _check(name, value, option)
            except ValueError as error:
                errors.append(str(error))
        if len(errors) == 1:
            raise ValueError(errors[0])
        wanted = " or ".join(_describe(option) for option in options)
        raise ValueError(f"{name} must be {wanted}, got {value!r}")
    if hint is bool:
        if not isinstance(value, bool | np.bool_):
            raise ValueError(f"{name} must be True or False, got {value!r}")
        return bool(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise ValueError(f"{name} must be an integer, got {value!r}")
        return int(value)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
            raise ValueError(f"{name} must be a number, got {value!r}")
        if not math.isfinite(float(value)):
            raise ValueError(f"{name} must be finite, got {value!r}")
        return value if type(value) is float else float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ValueError(f"{name} must be a string, got {value!r}")
        return value
    if hint is os.PathLike:
        if not isinstance(value, os.PathLike):
            raise ValueError(f"{name} must be a path, got {value!r}")
        return value
    if origin is tuple:
        return _check_tuple(name, value, typing.get_args(hint))
    if dataclasses.is_dataclass(hint) and isinstance(hint, type):
        if not isinstance(value, hint):
            raise ValueError(f"{name} must be a {hint.__name__}, got {type(value).__name__}")
        return value
    return value  # dicts, callables, arrays: the owner checks what it needs


def _describe(hint: Any) -> str:
    names = {bool: "True or False", int: "an integer", float: "a finite number",
             str: "a string", os.PathLike: "a path", type(None): "None"}  # fmt: skip
    if hint in names:
        return names[hint]
    return "a tuple" if typing.get_origin(hint) is tuple else getattr(hint, "__name__", str(hint))


def _check_tuple(name: str, value: Any, args: tuple) -> tuple:
    if isinstance(value, str | bytes) or not isinstance(value, tuple | list):
        raise ValueError(f"{name} must be a tuple, got {value!r}")
    if len(args) == 2 and args[1] is Ellipsis:
        kinds = [args[0]] * len(value)
    else:
        kinds = list(args)
        if len(value) != len(kinds):
            raise ValueError(f"{name} must have {len(kinds)} entries, got {value!r}")
    items = tuple(
        _check(f"{name}[{i}]", item, kind)
        for i, (item, kind) in enumerate(zip(value, kinds, strict=True))
    )
    return (
        items
        if isinstance(value, list) or any(a is not b for a, b in zip(items, value, strict=True))
        else value
    )
