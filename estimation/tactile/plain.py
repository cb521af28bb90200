"""The JSON form of the frozen dataclasses that the model and data files store.

A model file holds its network's config and its pad geometry, a data manifest its pad
geometry, as plain values (tuples as lists), so that the files load with
``torch.load(..., weights_only=True)`` and ``json.load``.
"""

from __future__ import annotations

from dataclasses import asdict, fields
from typing import Any

__all__ = ["from_plain", "to_plain"]


def to_plain(config: Any) -> dict[str, Any]:
    """A dataclass as JSON-ready values (tuples as lists)."""
    return {
        key: list(value) if isinstance(value, tuple) else value
        for key, value in asdict(config).items()
    }


def from_plain(cls: Any, plain: dict[str, Any]) -> Any:
    """A dataclass ``cls`` from its JSON form (lists back to tuples).

    Raises:
        ValueError: For a field ``cls`` does not have.
    """
    unknown = set(plain) - {item.name for item in fields(cls)}
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields {sorted(unknown)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in plain.items()})
