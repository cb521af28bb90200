"""Objects named ``"module:attribute"``, imported on first use.

The registries (estimators, tactile sources, env entry points, policies) name their classes
this way, so an optional dependency (CHSEL's torch stack, Stable-Baselines3) is only imported
when it is asked for.
"""

from __future__ import annotations

import importlib
from typing import Any


def import_object(spec: str) -> Any:
    """Returns the attribute named by ``spec``, ``"package.module:attribute"``.

    Raises:
        ValueError: If ``spec`` is not of that form.
        ImportError: If the module cannot be imported (an optional extra not installed).
        AttributeError: If the module has no such attribute.
    """
    module_name, separator, attribute = spec.partition(":")
    if not separator or not module_name or not attribute:
        raise ValueError(f"{spec!r} is not of the form 'package.module:attribute'")
    return getattr(importlib.import_module(module_name), attribute)
