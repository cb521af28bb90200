"""A local Ray instance for the module's tests: two CPUs, no dashboard, shut down after."""

from __future__ import annotations

import logging

import pytest


@pytest.fixture(scope="module")
def ray_instance():
    """``ray.init(num_cpus=2)`` for the tests of one module; yields the ``ray`` module."""
    ray = pytest.importorskip("ray", reason='the Ray tests need pip install -e ".[ray]"')
    ray.init(
        num_cpus=2, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False
    )
    yield ray
    ray.shutdown()
