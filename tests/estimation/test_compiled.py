"""The compiled kernels' cache: its stamp follows the callees' sources; stale entries recompile."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from estimation import compiled

REPO = Path(__file__).resolve().parents[2]

DEPENDENCY = """
from estimation import compiled

@compiled.njit(inline="always")
def offset(x):
    return x + {offset}
"""
# `scaled` calls `shifted`, defined after it, which calls into `dep` both ways: by a name
# imported from it and as the module's attribute.
CALLER = """
from estimation import compiled
import {package}.dep as dep
from {package}.dep import offset

@compiled.njit
def scaled(x):
    return 2.0 * shifted(x)

@compiled.njit
def shifted(x):
    return offset(x) + dep.offset(0.0)
"""


def _write_package(root: Path, name: str, offset: float) -> None:
    package = root / name
    package.mkdir(exist_ok=True)
    (package / "__init__.py").write_text("")
    (package / "dep.py").write_text(DEPENDENCY.format(offset=offset))
    (package / "caller.py").write_text(CALLER.format(package=name))
    (package / "unrelated.py").write_text("VALUE = 1\n")


def _import_caller(root: Path, name: str, monkeypatch):
    monkeypatch.syspath_prepend(str(root))
    importlib.invalidate_caches()
    return importlib.import_module(f"{name}.caller")


def test_the_dependencies_are_the_callees_files_reached_through_other_kernels(
    tmp_path, monkeypatch
):
    _write_package(tmp_path, "stamp_pkg_a", 1.0)
    caller = _import_caller(tmp_path, "stamp_pkg_a", monkeypatch)
    dep_file = str(tmp_path / "stamp_pkg_a" / "dep.py")
    assert compiled.dependency_files(caller.scaled.py_func) == {dep_file}
    assert compiled.dependency_files(caller.shifted.py_func) == {dep_file}
    # The project's own kernels: the factors' reach the SDF kernels, through each other too.
    from estimation.factors import kernels
    from estimation.geometry import sdf_kernels

    for kernel in (kernels.contact_step, kernels.geometric_consistency, kernels.non_penetration):
        assert compiled.dependency_files(kernel.py_func) == {sdf_kernels.__file__}
    assert compiled.dependency_files(kernels.huber.py_func) == set()


def test_the_stamp_changes_with_a_dependency_s_content_and_only_then(tmp_path, monkeypatch):
    _write_package(tmp_path, "stamp_pkg_b", 1.0)
    caller = _import_caller(tmp_path, "stamp_pkg_b", monkeypatch)
    package = tmp_path / "stamp_pkg_b"
    before = compiled.dependency_digest(caller.scaled.py_func)
    (package / "unrelated.py").write_text("VALUE = 2\n")
    assert compiled.dependency_digest(caller.scaled.py_func) == before
    # Same size, so neither the length nor (within a second) the mtime tells them apart.
    (package / "dep.py").write_text(DEPENDENCY.format(offset=3.0))
    assert compiled.dependency_digest(caller.scaled.py_func) != before


def test_an_edited_dependency_recompiles_its_cached_callers(tmp_path):
    # Each run is a fresh process, as after an edit: the first compiles and caches, the
    # second loads the cache, the third sees the edited dependency and must not load it.
    _write_package(tmp_path, "stamp_pkg_c", 1.0)
    script = textwrap.dedent(
        """
        from stamp_pkg_c import caller
        print(caller.scaled(1.0), sum(caller.scaled.stats.cache_hits.values()))
        """
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(REPO)])}
    env.pop("NUMBA_CACHE_DIR", None)

    def run() -> list[str]:
        done = subprocess.run(
            [sys.executable, "-c", script], env=env, cwd=tmp_path, capture_output=True, text=True
        )
        assert done.returncode == 0, done.stderr
        return done.stdout.split()

    assert run() == ["6.0", "0"]  # 2 (x + 1 + 1)
    assert run() == ["6.0", "1"]  # from the cache
    (tmp_path / "stamp_pkg_c" / "dep.py").write_text(DEPENDENCY.format(offset=3.0))
    assert run() == ["14.0", "0"]  # 2 (x + 3 + 3), recompiled
    assert list((tmp_path / "stamp_pkg_c" / "__pycache__").glob("caller.scaled-*.nbi"))


def test_the_decorator_refuses_a_cache_option():
    with pytest.raises(TypeError, match="always caches"):
        compiled.njit(cache=False)
