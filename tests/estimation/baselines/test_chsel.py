"""The CHSEL baseline: a clear error without its extra, and a tiny deterministic case."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from estimation.geometry.sdf import SdfConfig, signed_distance_field
from estimation.geometry.se3 import transform_points


def test_chsel_without_its_extra_names_the_extra(monkeypatch):
    from estimation.baselines.chsel import Chsel

    monkeypatch.setitem(sys.modules, "chsel", None)  # what a missing package looks like
    with pytest.raises(ImportError, match=r"pip install -e \"\.\[baselines\]\""):
        Chsel()


def test_chsel_registers_a_tiny_case_and_is_deterministic(wrench, run_estimator, step_adds):
    pytest.importorskip("chsel", reason='the CHSEL baseline needs pip install -e ".[baselines]"')
    from estimation.baselines.chsel import Chsel, ChselConfig

    scene, frames, observations = wrench
    config = ChselConfig(particles=4, qd_iterations=5, max_points=100, free_points=100)
    global_state = np.random.get_state()[1].copy()  # noqa: NPY002 (CHSEL must not touch it)
    runs = [run_estimator(Chsel(config), scene, observations[:2], seed=3) for _ in range(2)]
    np.testing.assert_array_equal(np.random.get_state()[1], global_state)  # noqa: NPY002
    first, second = runs
    np.testing.assert_array_equal(first[-1].world_T_object, second[-1].world_T_object)
    estimate = first[-1]
    assert estimate.trusted and np.all(np.isfinite(estimate.world_T_object))
    assert estimate.contact_point_world.shape == (3,)
    # Still consistent with the t = 0 cloud: CHSEL registered it, it did not wander off.
    object_sdf = signed_distance_field(scene.object_mesh, SdfConfig(voxel_m=5e-4))
    object_p = transform_points(
        np.linalg.inv(estimate.gripper_T_object_rest), observations[0].points_gripper
    )
    assert np.median(np.abs(object_sdf.value(object_p))) < 1.5e-3
    assert step_adds(scene, frames[:2], first)[-1] < 0.05
