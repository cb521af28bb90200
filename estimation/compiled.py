"""numba's ``njit`` with a disk cache that goes stale with the kernels a kernel calls.

numba's ``cache=True`` stamps a function's cache entry with its own source file only, yet the
entry holds the machine code of every compiled function it calls. A kernel that calls into
another module (:mod:`estimation.factors.kernels` into :mod:`estimation.geometry.sdf_kernels`)
would therefore keep the old code of its callees after they are edited. :func:`njit` compiles
and caches as ``numba.njit(cache=True)`` does, in the same places (the module's
``__pycache__``, else numba's user-wide cache folder where the tree is read-only), and also
stamps each entry with the content of every other source file whose compiled functions it
reaches, directly or through other kernels: editing any of them recompiles it.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
from collections.abc import Callable, Iterator
from pathlib import Path
from types import CodeType, FunctionType, ModuleType
from typing import Any, TypeVar, cast, overload

import numba
from numba.core.caching import FunctionCache, IndexDataCacheFile
from numba.core.dispatcher import Dispatcher

F = TypeVar("F", bound=Callable[..., Any])


@overload
def njit(py_func: F, /) -> F: ...


@overload
def njit(**options: Any) -> Callable[[F], F]: ...


def njit(py_func: F | None = None, /, **options: Any) -> F | Callable[[F], F]:
    """Compiles a function as ``numba.njit(**options)`` with a :class:`DependencyCache`.

    Used as ``@njit`` or ``@njit(inline="always")``; the disk cache is always on.

    Args:
        py_func: The function to compile (given by the bare decorator).
        **options: numba's ``njit`` options, but ``cache``.

    Raises:
        TypeError: If ``cache`` is among the options.
    """
    if "cache" in options:
        raise TypeError("estimation.compiled.njit always caches; drop the cache option")
    if py_func is None:
        return cast(Callable[[F], F], functools.partial(njit, **options))
    if not isinstance(py_func, FunctionType):
        raise TypeError(f"estimation.compiled.njit compiles functions, got {py_func!r}")
    dispatcher = numba.njit(**options)(py_func)
    if isinstance(dispatcher, Dispatcher):  # not so under NUMBA_DISABLE_JIT
        # What Dispatcher.enable_caching() does, with this cache in place of numba's.
        dispatcher._cache = DependencyCache(py_func)  # type: ignore[attr-defined]
    return cast(F, dispatcher)


class DependencyCache(FunctionCache):
    """numba's per-function disk cache, its index stamped with the callees' sources too.

    The stamp is numba's own (the content of the function's file) and
    :func:`dependency_digest`. It is taken at the first load or save, not at decoration:
    by then the defining module has run to its end, so every callee it names exists.
    """

    def __init__(self, py_func: FunctionType):
        super().__init__(py_func)
        self._stamped = False

    def load_overload(self, sig: Any, target_context: Any) -> Any:
        """Loads a compiled overload from disk, or None where the entry is missing or stale."""
        self._stamp()
        return super().load_overload(sig, target_context)

    def save_overload(self, sig: Any, data: Any) -> None:
        """Saves a compiled overload under the full stamp."""
        self._stamp()
        super().save_overload(sig, data)

    def flush(self) -> None:
        """Empties the index."""
        self._stamp()
        super().flush()

    def _stamp(self) -> None:
        if self._stamped:
            return
        stamp = (self._impl.locator.get_source_stamp(), dependency_digest(self._py_func))
        self._cache_file = IndexDataCacheFile(self.cache_path, self._impl.filename_base, stamp)
        self._stamped = True


def dependency_digest(py_func: FunctionType) -> str:
    """SHA-256 hex digest of the content of :func:`dependency_files` (in path order)."""
    digest = hashlib.sha256()
    for path in sorted(dependency_files(py_func)):
        try:
            digest.update(hashlib.sha256(Path(path).read_bytes()).digest())
        except OSError:  # no file behind it (a zip or a frozen build): its name stands in
            digest.update(path.encode())
    return digest.hexdigest()


def dependency_files(py_func: FunctionType) -> set[str]:
    """The source files, but its own, of the compiled functions ``py_func`` calls.

    It calls them directly or through other compiled functions. A callee is a numba
    dispatcher that the function's code names, as a global (``trilinear``) or as a module's
    attribute (``sdf_kernels.trilinear``), or that a closure holds.
    """
    seen = {py_func}
    stack = [py_func]
    files = set()
    while stack:
        for callee in _callees(stack.pop()):
            if callee not in seen:
                seen.add(callee)
                stack.append(callee)
                files.add(inspect.getfile(callee))
    files.discard(inspect.getfile(py_func))
    return files


def _callees(function: FunctionType) -> Iterator[FunctionType]:
    """The Python functions of the dispatchers ``function`` names or closes over."""
    names = set(_names(function.__code__))
    candidates = []
    for name in names:
        value = function.__globals__.get(name)
        if isinstance(value, ModuleType):
            # The module's own namespace, so that no module __getattr__ runs.
            candidates += [vars(value).get(attribute) for attribute in names]
        else:
            candidates.append(value)
    candidates += [cell.cell_contents for cell in function.__closure__ or ()]
    for candidate in candidates:
        if isinstance(candidate, Dispatcher) and isinstance(candidate.py_func, FunctionType):
            yield candidate.py_func


def _names(code: CodeType) -> Iterator[str]:
    """The global and attribute names a code object uses, with its nested ones'."""
    yield from code.co_names
    for constant in code.co_consts:
        if isinstance(constant, CodeType):
            yield from _names(constant)
