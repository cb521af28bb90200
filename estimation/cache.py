"""The on-disk cache for generated assets (SDF grids, convex decompositions, Bullet meshes).

``$TACGRAPH_CACHE`` or ``~/.cache/tacgraph_gym``. Files are written beside their target and
renamed into place, so a killed process never leaves a half-written file and concurrent
workers share one.
"""

from __future__ import annotations

import io
import os
import tempfile
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = ["atomic_write", "cache_dir", "npz_bytes"]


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


def npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """A compressed ``.npz`` of ``arrays`` whose bytes depend on the arrays alone.

    ``numpy.savez_compressed`` stamps each member with the time it was written, so the same
    data saved twice differs; here every member carries the zip epoch (1980-01-01) instead,
    so a file made again is byte-identical (on another machine too, given the same numpy and
    zlib). ``numpy.load`` reads it as any
    ``.npz`` (``allow_pickle=False`` suffices: object arrays are refused here).

    Raises:
        ValueError: For an object array (it would need pickle).
    """
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, value in arrays.items():
            array = np.asanyarray(value)
            if array.dtype.hasobject:
                raise ValueError(f"{name}: object arrays cannot be stored without pickle")
            member = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            member.compress_type = zipfile.ZIP_DEFLATED
            with archive.open(member, "w", force_zip64=True) as handle:
                np.lib.format.write_array(handle, array, allow_pickle=False)
    return buffer.getvalue()
