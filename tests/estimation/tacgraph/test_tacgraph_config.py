"""TacGraphConfig refuses settings out of range, naming the field."""

from __future__ import annotations

import pytest

from estimation.tacgraph.config import TacGraphConfig


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"particles": 0}, "particles"),
        ({"oversample": 0}, "oversample"),
        ({"tie_ratio": 0.5}, "tie_ratio"),
        ({"max_oversample": 2}, "max_oversample"),
        ({"cull_tie_margin": -1.0}, "cull_tie_margin"),
        ({"duplicate_m": -1.0}, "duplicate_m"),
        ({"redo_rise": -1.0}, "redo_rise"),
        ({"redo_cost_margin": -1.0}, "redo_cost_margin"),
        ({"retire_cost_margin": -1.0}, "retire_cost_margin"),
        ({"redo_max_particles": 0}, "redo_max_particles"),
        ({"contender_redos": -1}, "contender_redos"),
        ({"contender_redos": True}, "contender_redos"),
        ({"contender_redos": 1.0}, "contender_redos"),
        ({"vertex_samples": -1}, "vertex_samples"),
        ({"marginalize_lag": 0}, "marginalize_lag"),
        ({"step_control": True, "lm_iterations": 0}, "lm_iterations"),
    ],
)
def test_bad_settings_are_refused(changes, match):
    with pytest.raises(ValueError, match=match):
        TacGraphConfig(**changes)


def test_without_step_control_lm_iterations_are_not_needed():
    assert TacGraphConfig(step_control=False, lm_iterations=0).lm_iterations == 0
