"""The tactile-source registry and the helpers every source shares."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.tactile import shipped_weights_present
from tacgraph_gym.tactile.oracle import OracleNoiseConfig, OracleTactileSource
from tacgraph_gym.tactile.source import (
    TACTILE_SOURCES,
    default_tactile_source,
    make_tactile_source,
    subsample_rows,
)


def test_sources_are_made_by_name_with_their_arguments():
    config = OracleNoiseConfig(force_sigma_n=0.2)
    source = make_tactile_source("oracle", config=config)
    assert isinstance(source, OracleTactileSource) and source.config is config
    with pytest.raises(ValueError, match="unknown tactile source 'learned-v9'.*oracle, learned"):
        make_tactile_source("learned-v9")


def test_every_registered_source_names_itself():
    assert set(TACTILE_SOURCES) == {"oracle", "learned"}
    assert make_tactile_source("oracle").name == "oracle"


def test_the_default_source_is_learned_where_the_weights_are_shipped():
    expected = "learned" if shipped_weights_present() else "oracle"
    assert default_tactile_source() == expected


def test_subsampling_keeps_the_original_order_and_at_most_the_count():
    points = np.arange(30.0).reshape(10, 3)
    rng = np.random.default_rng(0)
    assert subsample_rows(points, 10, rng) is points
    subset = subsample_rows(points, 4, rng)
    assert subset.shape == (4, 3)
    assert np.all(np.diff(subset[:, 0]) > 0)
    assert all(any(np.array_equal(row, point) for point in points) for row in subset)
