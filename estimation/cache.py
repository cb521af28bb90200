"""The on-disk cache for generated assets (SDF grids, convex decompositions, Bullet meshes).

``$TACGRAPH_CACHE`` or ``~/.cache/tacgraph_gym``. Files are written beside their target and
renamed into place, so a killed process never leaves a half-written file and concurrent
workers share one.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

__all__ = ["atomic_write", "cache_dir"]


def cache_dir(kind: str) -> Path:
    """The cache folder for one kind of asset (not created)."""
    root = os.environ.get("TACGRAPH_CACHE") or Path.home() / ".cache" / "tacgraph_gym"
    return Path(root) / kind


def atomic_write(path: Path, write: Callable[[IO[Any]], object], binary: bool = True) -> None:
    """Calls ``write(handle)`` on a temporary file beside ``path``, then renames it to ``path``.

    Raises:
        OSError: If the folder cannot be made or the file written; nothing is left behind.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(
        "wb" if binary else "w", dir=path.parent, prefix=path.stem, suffix=".tmp", delete=False
    ) as handle:
        temp_name = handle.name
        try:
            write(handle)
        except BaseException:
            handle.close()
            os.unlink(temp_name)
            raise
    try:
        os.replace(temp_name, path)
    except OSError:
        os.unlink(temp_name)
        raise
